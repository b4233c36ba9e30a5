"""The Typer application object; subcommand modules attach their commands to it."""

from __future__ import annotations

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

app = typer.Typer(
    name="posereg",
    help="6D object pose from depth + mask by learned point cloud registration (Match Normalization).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)


def progress_bar(label: str, *, info: bool = False, remaining: bool = False, **kw) -> Progress:
    """Every command's progress bar: ``label`` (rich markup; ``{task.description}`` for the task's), bar,
    done / total, the task's ``info`` field when asked, elapsed and optionally remaining time. ``kw`` go to
    :class:`rich.progress.Progress` (console: stdout unless given)."""
    columns = [TextColumn(label), BarColumn(), MofNCompleteColumn()]
    if info:
        columns.append(TextColumn("{task.fields[info]}"))
    columns.append(TimeElapsedColumn())
    if remaining:
        columns.append(TimeRemainingColumn())
    return Progress(*columns, **{"console": console, **kw})
