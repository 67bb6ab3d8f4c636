"""`rmuscle build-pack`: recorded episodes → a task pack (zarr v3), written atomically.

    rmuscle build-pack data/bottle --out packs/bottle.zarr --preset default
    rmuscle build-pack data/bottle --out s3://bucket/bottle.zarr --profile profile.json --json
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from rmuscle_cli.output import console, emit_json, storage_options
from rmuscle_cli.presets import Preset
from runtime.errors import BadInputError

app = typer.Typer()


@app.command("build-pack")
def build_pack(
    dataset: Annotated[Path, typer.Argument(help="A LeRobotDataset written by `rmuscle record`.")],
    out: Annotated[str, typer.Option(help="Pack path or fsspec URL (s3://…).")],
    model: Annotated[str, typer.Option(help="'embedded' or a LeRobot pi05 checkpoint directory.")] = "embedded",
    profile: Annotated[Optional[Path], typer.Option(help="profile.json from `rmuscle profile` (sets the ratios).")] = None,
    preset: Annotated[Optional[Preset], typer.Option(help="Ratios preset when no profile is given.")] = None,
    task: Annotated[Optional[str], typer.Option(help="Instruction to pack when the dataset holds several.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object only.")] = False,
) -> None:
    """Build compact inputs and group-shared neuron masks for every recorded policy call."""
    if profile is not None and preset is not None:
        raise BadInputError("--profile and --preset exclude each other; pick one")
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from builders.build_pack import build_pack as run

    out_console = console(json_out)
    with Progress(TextColumn("building pack"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=out_console, transient=True) as progress:
        bar = progress.add_task("entries", total=None)
        summary = run(dataset, out, model, profile, preset.value if preset else None, task, storage_options(out),
                      on_entry=lambda j, n: progress.update(bar, completed=j + 1, total=n))
    d = summary.as_dict()
    if json_out:
        emit_json(d)
        return
    out_console.print(f"pack [bold]{d['pack']}[/]: {d['entries']} entries from {d['episodes']} episodes of "
                      f"{d['task']}, ρp={d['rho_p']} ρn={d['rho_n']}, {d['bytes'] / 1e6:.2f} MB "
                      f"({d['s_per_entry'] * 1e3:.0f} ms per entry)")
