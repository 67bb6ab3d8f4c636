"""`rmuscle build-pack`: recorded episodes → a task pack (zarr v3), written atomically.

    rmuscle build-pack data/bottle --out packs/bottle.zarr --preset default
    rmuscle build-pack data/bottle --out s3://bucket/bottle.zarr --profile profile.json --json
    rmuscle build-pack data/bottle data/stack --out packs/ --preset default --ray auto   # packs/bottle.zarr, packs/stack.zarr

With several datasets `--out` is a folder (or URL prefix) and each pack is named after its dataset's folder;
they build as independent units, in this process or on Ray (`--ray`), resumable with `--resume` (a local
`--out` keeps each finished build's summary under OUT/.rmuscle-units).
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
    datasets: Annotated[list[Path], typer.Argument(
        metavar="DATASET...", help="LeRobotDatasets v3 (lerobot-record's, or rMuscle's); one pack each.")],
    out: Annotated[str, typer.Option(help="Pack path or fsspec URL (s3://…); with several datasets, the folder of the packs.")],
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
    ray: opt.Ray = None,
    workers: opt.Workers = None,
    unit_threads: opt.UnitThreads = None,
    resume: opt.Resume = False,
) -> None:
    """Build compact inputs and group-shared neuron masks for every recorded policy call."""
    if profile is not None and preset is not None:
        raise BadInputError("--profile and --preset exclude each other; pick one")
    if profile is not None:
        from builders.profile_format import read_profile

        read_profile(profile)  # its schema, before the model loads (its fingerprint is checked against the model's)
    if len(datasets) > 1 or ray or resume:
        return _build_units(datasets, out, model, config, tokenizer, lerobot_version, dtype, call_every, success_episodes,
                            failed_episodes, camera_map, arms, base, admit, max_new_episodes, profile, preset, task,
                            overwrite, json_out, ray, workers, resume, unit_threads)
    dataset = datasets[0]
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


def pack_targets(datasets: list[Path], out: str) -> list[str]:
    """Where each dataset's pack goes: `out` itself for one dataset, else OUT/<dataset folder>.zarr."""
    if len(datasets) == 1:
        return [out]
    names = [d.resolve().name for d in datasets]
    if len(set(names)) != len(names):
        raise BadInputError(f"several datasets share a folder name ({', '.join(sorted(n for n in set(names) if names.count(n) > 1))}); "
                            "each pack is named after its dataset's folder: rename one, or build them apart")
    return [f"{out.rstrip('/')}/{n}.zarr" for n in names]


def _build_units(datasets, out, model, config, tokenizer, lerobot_version, dtype, call_every, success_episodes,
                 failed_episodes, camera_map, arms, base, admit, max_new_episodes, profile, preset, task, overwrite,
                 json_out, ray, workers, resume, threads) -> None:
    """Each dataset's pack as a unit (builders/units.py): checked here before any build, built here or on Ray."""
    from dataclasses import asdict

    from builders.pack_writer import check_target
    from builders.units import Unit, ray_address, run_units, shared_path
    from rmuscle_cli.output import unit_progress

    targets = [shared_path(t) for t in pack_targets(datasets, out)]
    local_out = "://" not in out or out.startswith("file://")
    if resume and not local_out:
        raise BadInputError("--resume keeps the finished builds' summaries beside the packs: it needs a local --out")
    units = []
    precision = None
    for dataset, target in zip(datasets, targets):
        prep = opt.prepare(dataset, model, config, tokenizer, call_every, success_episodes, failed_episodes, camera_map,
                           arms, lerobot_version=lerobot_version)
        load = opt.unit_model(prep, dtype, precision)
        precision = load["dtype"]
        units.append(Unit(f"pack-{Path(target).name.removesuffix('.zarr')}", "builders.build_pack:build_pack_unit", {
            "dataset": str(dataset.resolve()), "out": target, **load,
            "profile": str(profile.resolve()) if profile else None,
            "preset": preset.value if preset else None, "task": task, "storage_options": storage_options(target),
            "source": asdict(prep.source), "arms": arms, "base": base, "admit": Admit(admit).value,
            "max_new_episodes": max_new_episodes, "overwrite": overwrite}, group=f"{load['model']}|{precision}"))
    folder = Path(out.removeprefix("file://"))
    units_dir = (folder if len(datasets) > 1 else folder.parent) / ".rmuscle-units" if local_out else None
    kept = set()
    if resume and units_dir is not None:
        from builders.units import kept_result

        kept = {u.name for u in units if kept_result(units_dir, u, threads) is not None}
    for u, target in zip(units, targets):
        if u.name not in kept:
            check_target(target, overwrite, storage_options(target))  # before any build
    with unit_progress("building packs") as on_progress:
        results = run_units(units, units_dir, ray_address(ray), resume, on_progress, workers=workers, threads=threads)
    packs = list(results.values())
    if json_out:
        emit_json({"packs": packs})
        return
    out_console = console(json_out)
    for d in packs:
        out_console.print(f"pack [bold]{d['pack']}[/] (v{d['version']}): {d['entries']} entries from {d['episodes']} "
                          f"episodes of {d['task']}, ρp={d['rho_p']} ρn={d['rho_n']}, {d['bytes'] / 1e6:.2f} MB, "
                          f"content {d['content'][:12]}", highlight=False)
