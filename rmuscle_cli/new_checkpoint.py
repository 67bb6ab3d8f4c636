"""`rmuscle new-checkpoint`: a small random checkpoint in LeRobot's layout, for your robot's cameras and sizes.

    rmuscle new-checkpoint --out ckpt/tiny                       # π0.5 tiny, the workstation's two cameras, 14 joints
    rmuscle new-checkpoint --family xvla --cameras top,wrist --state-dim 8 --action-dim 7 --out ckpt/franka
    rmuscle new-checkpoint --out ckpt/mine --stats-from data/served   # the normaliser from a dataset's statistics
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from rmuscle_cli import options as opt
from rmuscle_cli.output import console, emit_json
from runtime.family import names
from runtime.sources import EMBEDDED_CAMERAS

app = typer.Typer()


Family = Enum("Family", {name: name for name in names()}, type=str)  # the registered families (runtime/family.py)


@app.command("new-checkpoint")
def new_checkpoint(
    out: Annotated[Path, typer.Option(help="Checkpoint directory to write (must be free, or hold one with --overwrite).")],
    family: Annotated[Family, typer.Option(help="Model family.")] = Family("pi05"),
    config: Annotated[str, typer.Option(
        help="Named sizes: 'tiny' (every family, seconds on a CPU), or π0.5's bench/pi05, X-VLA's xvla_embedded/xvla.")] = "tiny",
    cameras: Annotated[str, typer.Option(help="Camera names, comma separated, as your robot sends them.")] = ",".join(EMBEDDED_CAMERAS),
    state_dim: Annotated[int, typer.Option(callback=opt.number(1, 256), help="Joint-state size.")] = 14,
    action_dim: Annotated[Optional[int], typer.Option(callback=opt.number(1, 256), help="Action size (default: the state's).")] = None,
    image_size: Annotated[Optional[int], typer.Option(callback=opt.number(14, 1024), help="The model's input image side (default: the config's).")] = None,
    stats_from: Annotated[Optional[Path], typer.Option(help="A LeRobotDataset whose meta/stats.json becomes the normaliser.")] = None,
    seed: Annotated[int, typer.Option(callback=opt.number(0, opt.SEED_MAX), help="Seed of the random weights.")] = 0,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a checkpoint already at --out.")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object only.")] = False,
) -> None:
    """Write a randomly initialised checkpoint (config.json, model.safetensors, normaliser, tokenizer)."""
    from builders.new_checkpoint import new_checkpoint as run

    d = run(out, Family(family).value, config, tuple(c.strip() for c in cameras.split(",")), state_dim, action_dim,
            image_size, seed, stats_from, overwrite).as_dict()
    if json_out:
        emit_json(d)
        return
    console(False).print(f"checkpoint [bold]{d['out']}[/]: {d['family']} {d['config']}, {d['parameters'] / 1e6:.2f} M random "
                         f"parameters, cameras {d['cameras']} at {d['image_size']} px, state {d['state_dim']}-D, actions "
                         f"{d['action_dim']}-D; normaliser from {d['stats']}; tokenizer {d['tokenizer']} (a small "
                         "vocabulary: a trained checkpoint brings its own)", highlight=False)
