"""Root of the `rmuscle` CLI. Typed errors become one stderr line and an exit code here, once.

Command modules import only typer, rich and the standard library at the top; torch, zarr,
lerobot and sklearn are imported inside the command functions so `rmuscle --help` is instant.
"""

from __future__ import annotations

import sys
from typing import Annotated

import click
import typer
from typer.core import TyperGroup

from runtime import __version__
from runtime.errors import RMuscleError


class _RMuscleGroup(TyperGroup):
    """Turns `RMuscleError` into `rmuscle: error: <message>` on stderr and its exit code.

    Mapped inside the Click tree so `CliRunner` sees the same exit codes users do; anything
    that is not an `RMuscleError` is a bug and keeps its traceback.
    """

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except RMuscleError as exc:
            click.echo(f"rmuscle: error: {exc}", err=True)
            sys.exit(exc.exit_code)


app = typer.Typer(
    cls=_RMuscleGroup,
    name="rmuscle",
    help="rMuscle: reuse reference executions to speed up π0.5 policies at fixed workstations.",
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,  # locals can hold API keys or huge tensors
    add_completion=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"rmuscle {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                                    help="Print the version and exit.")] = False,
) -> None:
    """rMuscle command line."""


def _register() -> None:
    from rmuscle_cli import build_pack, cluster, demo, inspect, label, profile, record, serve, validate

    for module in (record, cluster, profile, build_pack, inspect, validate, serve, label, demo):
        app.add_typer(module.app)


_register()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
