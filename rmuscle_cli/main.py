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
            typer.echo(f"rmuscle: error: {exc}", err=True)
            sys.exit(exc.exit_code)

    def main(self, *args, standalone_mode: bool = True, **kwargs):
        """Click's own refusals (an unknown flag, a value outside its choices or range) in the same one-line form
        as every other, instead of typer's usage box."""
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            rv = super().main(*args, standalone_mode=False, **kwargs)
        except typer.Abort:
            typer.echo("rmuscle: aborted", err=True)
            sys.exit(1)
        except typer.TyperException as exc:  # typer's click: usage errors and bad parameters
            if type(exc).__name__ == "NoArgsIsHelpError":  # bare `rmuscle`: the help, as before
                exc.show()
            else:
                where = exc.ctx.command_path if getattr(exc, "ctx", None) is not None else "rmuscle"
                message = " ".join(exc.format_message().replace("Value error, ", "").split())
                typer.echo(f"rmuscle: error: {message} (see `{where} --help`)", err=True)
            sys.exit(exc.exit_code)
        sys.exit(rv if isinstance(rv, int) else 0)


app = typer.Typer(
    cls=_RMuscleGroup,
    name="rmuscle",
    help="rMuscle: reuse reference executions to speed up π0.5 and X-VLA policies at fixed workstations.",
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
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help=(
        "Show other libraries' warnings (each once) and debug logs; before the command: rmuscle -v profile …"))] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars or spinners.")] = False,
) -> None:
    """rMuscle command line."""
    from rmuscle_cli.output import configure

    configure(verbose, quiet)


def _register() -> None:
    from rmuscle_cli import build_pack, cluster, demo, inspect, label, new_checkpoint, profile, record, serve, validate

    for module in (record, cluster, profile, build_pack, inspect, validate, serve, label, new_checkpoint, demo):
        app.add_typer(module.app)


_register()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
