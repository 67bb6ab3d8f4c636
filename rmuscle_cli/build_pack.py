"""`rmuscle build-pack`: recorded episodes → a task pack (zarr v3), written atomically.

    rmuscle build-pack data/bottle --out packs/bottle.zarr --preset default
    rmuscle build-pack data/bottle --out s3://bucket/bottle.zarr --profile profile.json --json
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from rmuscle_cli import options as opt
from rmuscle_cli.output import console, emit_json, err_console, progress_console, storage_options
from rmuscle_cli.presets import Preset
from runtime.errors import BadInputError

app = typer.Typer()


class Admit(str, Enum):
    all = "all"
    thin = "thin"


@app.command("build-pack")
def build_pack(
    dataset: Annotated[Path, typer.Argument(help="A LeRobotDataset v3: lerobot-record's, or rMuscle's.")],
    out: Annotated[str, typer.Option(help="Pack path or fsspec URL (s3://…).")],
    model: opt.Model = None,
    config: opt.Config = None,
    tokenizer: opt.Tokenizer = None,
    lerobot_version: opt.LeRobotVersion = None,
    dtype: opt.Dtype = opt.DtypeChoice.auto,
    call_every: opt.CallEvery = None,
    success_episodes: opt.SuccessEpisodes = None,
    failed_episodes: opt.FailedEpisodes = None,
    camera_map: opt.CameraMap = None,
    arms: Annotated[Optional[str], typer.Option(
        help="The state's arm layout, JOINTS[+GRIPPERS] per arm in column order: 6+1,6+1 (ALOHA), 7+1 (Franka), "
             "5+1 (SO-100). Default by state size: 14, 8, 6 as those; else one arm of every column.")] = None,
    base: Annotated[Optional[str], typer.Option(
        help="A pack of this model to extend: the result is its next version (its entries plus the dataset's).")] = None,
    admit: Annotated[Admit, typer.Option(
        help="With --base: 'all' reference episodes, or 'thin': only those that add coverage to it, best first.")] = "all",
    max_new_episodes: Annotated[Optional[int], typer.Option(callback=opt.number(1, 100_000), help="At most this many new episodes.")] = None,
    profile: Annotated[Optional[Path], typer.Option(help="profile.json from `rmuscle profile` (sets the ratios).")] = None,
    preset: Annotated[Optional[Preset], typer.Option(help="Ratios preset when no profile is given.")] = None,
    task: Annotated[Optional[str], typer.Option(help="Instruction to pack when the dataset holds several.")] = None,
    overwrite: Annotated[bool, typer.Option(
        "--overwrite", help="Replace a pack already at --out (anything else there is never replaced).")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object only.")] = False,
) -> None:
    """Build compact inputs and group-shared neuron masks for every recorded policy call."""
    if profile is not None and preset is not None:
        raise BadInputError("--profile and --preset exclude each other; pick one")
    if profile is not None:
        from builders.profile_format import read_profile

        read_profile(profile)  # its schema, before the model loads (its fingerprint is checked against the model's)
    from builders.pack_writer import check_target

    prep = opt.prepare(dataset, model, config, tokenizer, call_every, success_episodes, failed_episodes, camera_map, arms,
                       lerobot_version=lerobot_version)
    check_target(str(out), overwrite, storage_options(out))  # before the model loads
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from builders.build_pack import build_pack as run

    out_console = console(json_out)
    bundle, said = opt.load_model(prep, dtype)
    source = prep.source
    with Progress(TextColumn("building pack"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=progress_console(), transient=True) as progress:
        bar = progress.add_task("entries", total=None)
        summary = run(dataset, out, bundle, profile, preset.value if preset else None, task, storage_options(out),
                      on_entry=lambda j, n: progress.update(bar, completed=j + 1, total=n), source=source, arms=arms,
                      base=base, admit=Admit(admit).value, max_new_episodes=max_new_episodes,
                      overwrite=overwrite)
    d = {**summary.as_dict(), **said}
    for note in d["notes"]:  # what was inferred or chosen: said on stderr in either mode
        err_console.print(f"[dim]{note}[/]", highlight=False)
    if json_out:
        emit_json(d)
        return
    out_console.print(f"pack [bold]{d['pack']}[/] (v{d['version']}, arms {d['arm_layout']}): {d['entries']} entries from {d['episodes']} episodes of "
                      f"{d['task']}, ρp={d['rho_p']} ρn={d['rho_n']}, {d['bytes'] / 1e6:.2f} MB "
                      f"({d['s_per_entry'] * 1e3:.0f} ms per entry, {d['dtype']})")
