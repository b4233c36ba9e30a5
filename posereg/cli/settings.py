"""A command's options made from its settings dataclass (``posereg.settings``), defined nowhere else.

``@with_settings(Cls, "name")`` gives the command one option per field (the everyday ones in ``--help``, the
rest hidden but accepted, so old command lines keep working), plus ``--config FILE``, ``--set key=value`` and
``--show-config`` (with :class:`SettingsCommand`, also without the command's arguments). The command receives
``settings: Cls``: defaults, then the config file, then the flags given, then ``--set``; a command that
declares ``config_file`` also gets the ``--config`` path (an input).
"""

from __future__ import annotations

import dataclasses
import inspect
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer
import typer.core

from posereg import settings as S
from posereg.cli.app import console

# how a value the user gave arrived (typer may vendor its own click: compared by name)
_SOURCES_GIVEN = ("COMMANDLINE", "ENVIRONMENT")


def flag_of(f: S.Field) -> list[str]:
    """The option's declarations: its ``flag`` (comma-separated names) or ``--name`` / ``--no-name``."""
    if f.flag:
        return [d.strip() for d in f.flag.split(",")]
    name = "--" + f.name.replace("_", "-")
    base, _ = S._base(f.type)
    return [f"{name}/--no-{f.name.replace('_', '-')}"] if base is bool else [name]


def _option(f: S.Field, shown: bool | None = None) -> Any:
    default = None if isinstance(f.default, list) else f.default
    hidden = not (f.everyday if shown is None else shown)
    return typer.Option(
        default, *flag_of(f), help=f.help, hidden=hidden, show_default=f.default not in (None, [])
    )


class SettingsCommand(typer.core.TyperCommand):
    """A command made by :func:`with_settings` (``@app.command(cls=SettingsCommand)``): ``--show-config``
    needs none of its arguments, since it prints the settings and exits before they are read."""

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        if "--show-config" not in args:
            return super().parse_args(ctx, args)
        required = [p for p in self.params if isinstance(p, typer.core.TyperArgument) and p.required]
        for p in required:
            p.required = False
        try:
            return super().parse_args(ctx, args)
        finally:
            for p in required:
                p.required = True


def show(values: Any) -> None:
    """``--show-config``: every setting with its help as a comment, as a TOML file ``--config`` reads."""
    help_of = {f.name: f.help for f in S.fields(type(values))}
    lines = []
    for key, value in S.to_dict(values).items():
        lines.append(f"# {help_of[key]}")
        lines.append(S.to_toml({key: value}).rstrip())
    console.print("\n".join(lines), markup=False, highlight=False, soft_wrap=True)


def with_settings(
    cls: type, section: str, shown: tuple[str, ...] | None = None
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorate a command ``fn(..., settings: cls)``: its other parameters (arguments) stay as they are.
    ``shown``: the settings ``--help`` lists (default: the fields marked everyday)."""

    def deco(fn: Callable[..., Any]) -> Callable[..., Any]:
        hints = typing.get_type_hints(fn, include_extras=True)
        own = [
            p.replace(annotation=hints.get(p.name, p.annotation))
            for p in inspect.signature(fn).parameters.values()
            if p.name not in ("settings", "config_file")
        ]
        wants_config = "config_file" in inspect.signature(fn).parameters  # to check outputs against it
        own_fields = set(cls.__dict__.get("__annotations__", {}))  # the command's own first, then inherited
        fields = sorted(S.fields(cls), key=lambda f: f.name not in own_fields)
        clash = {p.name for p in own} & {f.name for f in fields}
        assert not clash, f"{fn.__name__}: {clash} are both arguments and settings"
        kw = inspect.Parameter.KEYWORD_ONLY
        generated = [
            inspect.Parameter(
                f.name, kw, default=_option(f, None if shown is None else f.name in shown), annotation=f.type
            )
            for f in fields
        ]
        extra = [
            inspect.Parameter(
                "config_file",
                kw,
                default=typer.Option(
                    None, "--config", help="Settings file (TOML, YAML or JSON): any setting by name."
                ),
                annotation=Path | None,
            ),
            inspect.Parameter(
                "set_items",
                kw,
                default=typer.Option(None, "--set", help="key=value: one setting (repeatable; last wins)."),
                annotation=list[str] | None,
            ),
            inspect.Parameter(
                "show_config",
                kw,
                default=typer.Option(False, "--show-config", help="Print every setting and exit."),
                annotation=bool,
            ),
            inspect.Parameter("typer_context", kw, annotation=typer.Context),
        ]

        def command(**kwargs: Any) -> Any:
            ctx: typer.Context = kwargs.pop("typer_context")
            config_file, set_items = kwargs.pop("config_file"), kwargs.pop("set_items")
            show_config = kwargs.pop("show_config")
            values = (
                S.build(cls, S.read_config(config_file, section), str(config_file)) if config_file else None
            )
            given = {}
            for f in fields:
                value = kwargs.pop(f.name)
                if getattr(ctx.get_parameter_source(f.name), "name", None) in _SOURCES_GIVEN:
                    given[f.name] = [] if value is None and isinstance(f.default, list) else value
            values = dataclasses.replace(values, **given) if values is not None else cls(**given)
            if set_items:
                values = S.build(cls, S.parse_set(set_items), "--set", base=values)
            if show_config:
                show(values)
                raise typer.Exit(0)
            if wants_config:
                kwargs["config_file"] = config_file
            return fn(settings=values, **kwargs)

        command.__name__ = fn.__name__
        command.__qualname__ = fn.__qualname__
        command.__doc__ = fn.__doc__
        command.__module__ = fn.__module__
        params = own + generated + extra
        command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
        command.__annotations__ = {p.name: p.annotation for p in params}
        return command

    return deco
