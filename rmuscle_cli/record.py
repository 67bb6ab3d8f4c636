"""`rmuscle record`: run episodes on the synthetic workstation into a LeRobotDataset.

    rmuscle record --list-tasks
    rmuscle record --task bottle_to_pad --out data/bottle --episodes-per-region 4
    rmuscle record --task handover --out data/ho --policy embedded --resume --json
    MUJOCO_GL=egl rmuscle record --workstation metaworld --task pick-place --out data/pp --policy expert
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from rmuscle_cli import options as opt
from rmuscle_cli.output import console, emit_json, progress_console
from runtime.errors import BadInputError

app = typer.Typer()


@app.command()
def record(
    task: Annotated[Optional[str], typer.Option(help="Task family (see --list-tasks); Meta-World's as it spells them.")] = None,
    workstation: opt.Workstation = opt.WorkstationChoice.synthetic,
    out: Annotated[Optional[Path], typer.Option(help="Output LeRobotDataset directory.")] = None,
    episodes_per_region: Annotated[int, typer.Option(callback=opt.number(1, 10_000), help="Episodes per workspace region.")] = 2,
    regions: Annotated[Optional[int], typer.Option(callback=opt.number(1, 64), help="Workspace regions to use: 1-4 (quadrants; Meta-World: of the object's start box). Default: all.")] = None,
    policy: Annotated[str, typer.Option(help="expert | embedded | embedded-metaworld | CHECKPOINT_DIR | ws://HOST:PORT")] = "expert",
    config: opt.Config = None,
    tokenizer: opt.Tokenizer = None,
    lerobot_version: opt.LeRobotVersion = None,
    dtype: opt.Dtype = opt.DtypeChoice.auto,
    seed: Annotated[int, typer.Option(callback=opt.number(0, opt.SEED_MAX), help="Base seed; episode seeds derive from it.")] = 0,
    arms: Annotated[int, typer.Option(callback=opt.number(1, 2), help="1 or 2 arms (2 = 14-D joint state, like ALOHA).")] = 2,
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted recording.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output.")] = False,
    list_tasks: Annotated[bool, typer.Option("--list-tasks", help="List the task families and exit.")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object only.")] = False,
) -> None:
    """Record scripted-expert or policy episodes over regions x episodes-per-region."""
    ws = opt.WorkstationChoice(workstation).value
    out_console = console(json_out)
    if list_tasks:
        rows = _tasks(ws)
        if json_out:
            emit_json({"tasks": rows})
        else:
            for r in rows:
                tail = f"({r['arms']} arm) — {r['description']}" if ws == "synthetic" else "(MT10)" if r["mt10"] else ""
                out_console.print(f"[bold]{r['name']}[/]  “{r['instruction']}”  {tail}")
        return
    if task is None or out is None:
        raise BadInputError("--task and --out are required (or pass --list-tasks)")
    if resume and overwrite:
        raise BadInputError("--resume and --overwrite exclude each other; pick one")
    if policy != "expert" and not policy.startswith(("ws://", "wss://")):
        from runtime.sources import check_model, location

        check_model(policy, config, tokenizer, lerobot_version)  # from the files: refused before torch loads
        policy = location(policy)  # the dataset names its model so later commands find it from anywhere
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from builders.record import record as run_record, settings_for_policy

    if regions is None:
        from builders.workstation import station_config

        regions = station_config(ws, task).regions
    settings = settings_for_policy(policy, task=task, workstation=ws, episodes_per_region=episodes_per_region,
                                   regions=regions, seed=seed, arms=arms, config=config, tokenizer=str(tokenizer) if tokenizer else None,
                                   lerobot_version=lerobot_version,
                                   dtype=opt.DtypeChoice(dtype).value)
    said = opt.say_precision(dtype) if settings.runs_model else {}
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), console=progress_console(),
                  transient=True) as progress:
        bar = progress.add_task("episode", total=settings.max_steps)

        def start(i: int, n: int, region: int) -> None:
            progress.reset(bar, total=settings.max_steps, description=f"episode {i + 1}/{n} (region {region})")

        summary = run_record(out, settings, resume=resume, overwrite=overwrite, on_episode_start=start,
                             on_step=lambda t: progress.advance(bar))
    d = {**summary.as_dict(), **said}
    if json_out:
        emit_json(d)
        return
    rate = "n/a" if d["success_rate"] is None else f"{100 * d['success_rate']:.0f} %"
    out_console.print(f"recorded [bold]{d['recorded']}[/] episodes ({d['skipped']} already there) of "
                      f"{settings.task} with {policy} → {d['out']}: success {rate}, {d['frames']} frames, {d['calls']} policy calls")


def _tasks(workstation: str) -> list[dict]:
    if workstation == "synthetic":
        from builders.workstation import TASKS

        return [{"name": t.name, "instruction": t.instruction, "arms": t.arms_needed, "description": t.description}
                for t in TASKS.values()]
    from builders.metaworld_station import MT10, instruction, task_names

    return [{"name": n, "instruction": instruction(n), "mt10": n in MT10} for n in task_names()]
