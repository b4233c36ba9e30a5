"""Command-line shell over the library: parse, call the API, print. No logic of its own.

User errors (:class:`~posereg.errors.PoseregError`) print one line on stderr and exit with 2; so do an
``OSError`` or ``UnicodeDecodeError`` that escaped the checks (a safety net: readers name the file first).
"""

from __future__ import annotations

import functools
import importlib
import sys

import click
import typer

from posereg.cli.app import app, err_console
from posereg.errors import PoseregError

# Typer >= 0.2x vendors click as ``typer._click``: its exceptions are not click's, so catch both.
_EXIT: tuple[type[BaseException], ...] = (click.exceptions.Exit, typer.Exit)
_ABORT: tuple[type[BaseException], ...] = (click.exceptions.Abort, typer.Abort)
_USAGE: tuple[type[BaseException], ...] = (click.ClickException,)
try:
    from typer._click.exceptions import ClickException as _TyperClickException

    _USAGE += (_TyperClickException,)
except ImportError:  # older typer: plain click
    pass

# One module per subcommand; each attaches its command(s) to ``app`` on import.
_COMMANDS = ("synth", "prepare", "train", "register", "export", "evaluate", "symmetries", "track")
for _name in _COMMANDS:
    importlib.import_module(f"posereg.cli.{_name}")


@functools.cache
def _command() -> typer.core.TyperGroup:
    """The click command Typer makes of ``app``: built once (~25 ms), not at every call of :func:`main`."""
    return typer.main.get_command(app)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``posereg`` console script; returns the exit code."""
    try:
        rv = _command().main(args=argv, standalone_mode=False, prog_name="posereg")
        return int(rv) if isinstance(rv, int) else 0
    except PoseregError as e:
        err_console.print(f"[bold red]error:[/] {e}", highlight=False, soft_wrap=True)
        return 2
    except OSError as e:  # a file the checks could not foresee (disk full, permissions changed mid-run)
        where = f"{e.filename}: " if e.filename else ""
        err_console.print(f"[bold red]error:[/] {where}{e.strerror or e}", highlight=False, soft_wrap=True)
        return 2
    except UnicodeDecodeError as e:
        err_console.print(
            f"[bold red]error:[/] a file is not UTF-8 text ({e.reason} at byte {e.start})",
            highlight=False,
            soft_wrap=True,
        )
        return 2
    except _EXIT as e:
        return int(e.exit_code)
    except _USAGE as e:
        e.show()
        return 2
    except (*_ABORT, KeyboardInterrupt):
        err_console.print("interrupted", highlight=False)
        return 130


def _console_script() -> None:
    sys.exit(main())


__all__ = ["app", "main"]
