"""Train the embedded policy: the `tiny` π0.5 on scripted-expert demonstrations, on the CPU.

    python examples/train_embedded.py                      # ≈ 28 min on 2 cores, writes runtime/assets/embedded
    python examples/train_embedded.py --minutes 2 --episodes 20 --dagger-rounds 0 --out /tmp/quick
    python examples/train_embedded.py --family xvla        # the embedded X-VLA (`xvla_embedded`), assets/embedded_xvla
    python examples/train_embedded.py --family groot --stop-after 12000   # the embedded GR00T, assets/embedded_groot

`--family xvla` trains X-VLA instead, with the same recipe's stages (demonstrations, schedule,
DAgger) and X-VLA's own loss; its checkpoint is LeRobot's XVLAPolicy layout with a BART-layout
tokenizer. Its defaults are the shipped X-VLA's (its family's `embedded_recipe`; 35 min here, the 24-minute budget
ran 4,316 of a 5,030-step schedule): `--family xvla --steps 5030 --stop-after 4316` repeats it anywhere.

First it trains the policy from scratch on DART demonstrations (12,000 steps, ≈ 14 min with the
demonstrations). Fixed seeds throughout (demonstrations, initialisation, batches, noise). The time
budget (`--minutes`) may cut the schedule short on a slow machine, so the step counts depend on it;
training.json records both, and `--steps SCHEDULE --stop-after STEPS` repeats a run on any machine
(same torch version). The shipped weights are the defaults, run as they are (27.4 min here); on a
slower machine `--stop-after 12000` drops the budget and runs the same 12,000 steps.

Then `--dagger-rounds` (default 2) fine-tune it on its own closed-loop states (DAgger): each round a
policy drives fresh episodes, the scripted expert labels every state reached, and training
continues on all demonstrations so far. `--dagger-policy` names the driver per round: by default
the dense policy first (cheap: ≈ 1.5 min for 450 episodes), then the cached Default over packs of
its own reference executions, the policy rMuscle deploys (≈ 4.5 min), so the last round teaches
recovery from the states cached chunks lead to. `--init DIR` starts from a trained checkpoint
instead of training one (it still collects the base demonstrations, to train on them too).
Episodes are collected in `--workers` processes (default: one per core), each with one torch
thread: any number of workers collects the same episodes, ≈ 2.2× the episodes per second of one
process on 2 cores. Training uses `--threads`.
After training it evaluates the dense policy closed-loop on every task family and records the
result in training.json next to the weights.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from builders.rollout import PolicyActor, run_episode
from builders.train import (CHUNK_OFFSET, NOISE, collect_demos, collect_on_policy, concat_demos, export_embedded,
                            quantile_stats, train)
from builders.metaworld_station import MT10
from builders.workstation import station_config
from profiling.baselines import ABLATIONS, METHODS, PACK_FREE, PolicyFactory
from runtime.errors import BadInputError
from runtime.family import family_named, family_of_model, names
from runtime.policy import EMBEDDED_CAMERAS, DensePolicy, load_bundle
from runtime.preprocess import Normalizer

TASKS = ["bottle_to_pad", "stack_blocks", "handover"]
# what each workstation trains on: its tasks, the cameras and image side the model takes, the state/action size
WORKSTATION_SETUP = {
    "synthetic": {"tasks": TASKS, "cameras": EMBEDDED_CAMERAS, "image_size": None, "dim": 14},
    "metaworld": {"tasks": list(MT10), "cameras": ("corner2",), "image_size": 84, "dim": 4},
}
# each family declares its embedded config, directory and the recipe its shipped weights were trained with (the
# defaults of the options below): runtime/<family>/family.py


def new_model(args):
    """A fresh model of the family and config, fitted to the workstation's robot (cameras, image side, sizes)."""
    spec, ws = family_named(args.family), WORKSTATION_SETUP[args.workstation]
    if args.workstation == "synthetic" and args.image_size is None:
        return spec.new_model(args.config, seed=args.seed)
    return spec.new_model(spec.fitted_config(args.config, ws["cameras"], ws["dim"], ws["dim"],
                                             ws["image_size"] if args.image_size is None else args.image_size),
                          seed=args.seed)


def robot_sizes(workstation: str) -> dict:
    """export_embedded's action_dim, state_dim and cameras for the workstation's robot."""
    ws = WORKSTATION_SETUP[workstation]
    return {"action_dim": ws["dim"], "state_dim": ws["dim"], "cameras": ws["cameras"]}


def tokenizer_for(model):
    return family_of_model(model).shipped_tokenizer()


def image_size(model) -> int:
    return family_of_model(model).image_size(model.cfg)


def evaluate(path: Path, episodes: int, seed: int = 50_000, workstation: str = "synthetic",
             tasks: list[str] | None = None) -> dict:
    bundle = load_bundle(path)
    out = {}
    for name in tasks or TASKS:
        cfg = station_config(workstation, name, image_size=bundle.spec.image_size, cameras=bundle.spec.cameras)
        wins = [run_episode(cfg, PolicyActor(DensePolicy(bundle, seed=s)), seed + s, s % 4, bundle.cfg.chunk_size,
                            keep_frames=False).success for s in range(episodes)]
        out[name] = sum(wins) / len(wins)
    return out


def base_training(args, model, demos, norm, log) -> dict:
    """Train `model` from scratch on the expert demonstrations → the training card's entries."""
    # The budget decides the schedule length: estimate steps from a short timing run.
    budget = 60 * args.minutes
    steps = args.steps
    # Runs with --stop-after too: it draws from the global torch RNG, which the real run then continues.
    stamps: list[float] = []  # time the steady state: the first steps pay for warm-up
    train(new_model(args), demos, norm, tokenizer_for(model), steps=60, batch=args.batch,
          lr=args.lr, seed=args.seed, on_step=lambda step, loss: stamps.append(time.perf_counter()))
    per_step = (stamps[-1] - stamps[19]) / (len(stamps) - 20)
    cut = args.stop_after is not None
    if not cut:
        steps = min(steps, int(budget / per_step))
    print(f"training {steps} steps" + (f", stopping after {args.stop_after}" if cut else ""), flush=True)
    result = train(model, demos, norm, tokenizer_for(model), steps=steps, batch=args.batch, lr=args.lr,
                   seed=args.seed, time_budget_s=None if cut else budget, on_step=log,
                   stop_after=args.stop_after)
    return {"steps": result.steps, "schedule_steps": steps, "batch": args.batch, "lr": args.lr,
            "train_seconds": result.seconds, "loss_first_100": float(np.mean(result.losses[:100])),
            "loss_last_100": float(np.mean(result.losses[-100:]))}


def dagger(args, model, demos, norm, stats_lerobot, log, meta: dict) -> dict:
    """Rounds of DAgger: the current policy drives, the expert labels, training goes on over all the
    demonstrations so far (a fresh warm-up and cosine schedule each round, at --dagger-lr). Every
    round but the last is kept too, as OUT-roundN (the base training as OUT-round0), to compare rounds closed-loop."""
    from profiling.evaluate import reference_pack

    ws, dims, rounds = WORKSTATION_SETUP[args.workstation], robot_sizes(args.workstation), []
    for r in range(args.dagger_rounds):
        t0 = time.time()
        with tempfile.TemporaryDirectory(prefix="rmuscle-dagger-") as tmp:
            # The driving policy is its own copy: cache wrappers must not touch the model in training.
            ckpt = export_embedded(model, stats_lerobot, Path(tmp) / "policy", meta={}, **dims)
            packs = ()
            method = args.dagger_policy[min(r, len(args.dagger_policy) - 1)]  # the last one drives later rounds
            if method not in PACK_FREE:
                bundle = load_bundle(ckpt)
                packs = tuple((t, str(reference_pack(t, bundle, Path(tmp), workstation=args.workstation)))
                              for t in args.tasks)
            fresh = collect_on_policy(PolicyFactory(method, str(ckpt), packs, seed=r), args.tasks, args.dagger_episodes,
                                      model.cfg.chunk_size, image_size(model), ws["cameras"], seed=args.seed + r,
                                      workstation=args.workstation,
                                      chunk_offset=args.chunk_offset, expert_share=args.expert_share, workers=args.workers,
                                      on_episode=lambda i, n: print(f"\rdagger round {r + 1}: episodes {i}/{n}", end="", flush=True))
        demos = concat_demos(demos, fresh)
        print(f"\n{len(fresh.state)} new frames, {len(demos.state)} in all ({time.time() - t0:.0f} s)", flush=True)
        result = train(model, demos, norm, tokenizer_for(model), steps=args.dagger_steps, batch=args.batch,
                       lr=args.dagger_lr, seed=args.seed + 1 + r, on_step=log)
        rounds.append({"policy": method, "episodes_per_task": args.dagger_episodes, "new_frames": int(len(fresh.state)),
                       "frames": int(len(demos.state)), "steps": result.steps, "lr": args.dagger_lr,
                       "expert_share": args.expert_share, "collect_seconds": time.time() - t0 - result.seconds,
                       "train_seconds": result.seconds, "loss_last_100": float(np.mean(result.losses[-100:]))})
        if r + 1 < args.dagger_rounds:
            export_embedded(model, stats_lerobot, args.out.with_name(f"{args.out.name}-round{r + 1}"),
                            meta={**meta, "dagger": {"rounds": list(rounds)}}, **dims)
    return {"rounds": rounds}


def _methods(text: str) -> list[str]:
    names, known = [m.strip() for m in text.split(",")], METHODS + tuple(ABLATIONS)
    bad = [m for m in names if m not in known]
    if bad:  # an empty name ("a,,b" or "") is bad too
        raise argparse.ArgumentTypeError(f"unknown method {bad[0]!r}; choose from {', '.join(known)}")
    return names


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=None,
                   help="time budget for the base training alone: may cut --steps short on a slow machine")
    p.add_argument("--steps", type=int, default=12_000, help="step cap (the cosine schedule spans it)")
    p.add_argument("--episodes", type=int, default=None, help="expert episodes per task family (400; X-VLA 300)")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=None, help="peak learning rate (5 %% warm-up, then cosine; 8e-3, X-VLA 3e-3)")
    p.add_argument("--stop-after", type=int, default=None,
                   help="stop after this many steps, with --steps as the schedule and no time budget")
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--family", choices=names(), default="pi05", help="the model family to train")
    p.add_argument("--config", default=None,
                   help="named model config (runtime/pi05/config.py, runtime/xvla/config.py; default: each family's embedded_config)")
    p.add_argument("--chunk-offset", type=float, default=CHUNK_OFFSET,
                   help="largest chunk-target offset of the noisy demonstrations (rad / lift units)")
    p.add_argument("--init", type=Path, default=None,
                   help="start from this trained checkpoint (LeRobot layout) instead of training one")
    p.add_argument("--dagger-rounds", type=int, default=None, help="rounds of fine-tuning on the policy's own states (2; X-VLA 1)")
    p.add_argument("--dagger-episodes", type=int, default=150, help="policy-driven episodes per task family per round")
    p.add_argument("--dagger-steps", type=int, default=None, help="fine-tuning steps per round (3500; X-VLA 1500)")
    p.add_argument("--dagger-lr", type=float, default=None, help="2e-3; X-VLA 1e-3")
    p.add_argument("--dagger-policy", default=None, type=_methods, metavar="METHOD[,METHOD...]",
                   help="the method that drives the DAgger episodes; a list gives one per round (the last repeats)")
    p.add_argument("--expert-share", type=float, default=0.25, help="share of DAgger chunks the expert drives (β)")
    p.add_argument("--threads", type=int, default=2, help="torch threads for training")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="processes that collect episodes (one torch thread each; the same episodes for any number)")
    p.add_argument("--out", type=Path, default=None,
                   help="default: runtime/assets/embedded (π0.5), embedded_xvla, embedded_groot; on Meta-World "
                        "embedded_metaworld (π0.5)")
    p.add_argument("--workstation", choices=("synthetic", "metaworld"), default="synthetic",
                   help="where the demonstrations run: metaworld trains on MT10 (--tasks), camera corner2 at 84², 4-D")
    p.add_argument("--image-size", type=int, default=None,
                   help="camera side the model is fitted to (default: the config's; Meta-World 84)")
    p.add_argument("--tasks", default=None, help="comma-separated tasks (default: the synthetic three, or MT10)")
    args = p.parse_args()
    spec = family_named(args.family)
    args.config = args.config or spec.embedded_config
    if args.out is None:  # the family's shipped policy for that workstation
        if args.workstation != "synthetic" and args.workstation not in spec.embedded_at:
            p.error(f"{spec.label} ships no {args.workstation} policy to replace: pass --out DIR")
        args.out = spec.embedded_path(spec.embedded_for(args.workstation))
    for key, value in spec.embedded_recipe.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.chunk_offset < 0:
        p.error("--chunk-offset must be 0 or more (0: no chunk offsets)")
    if args.dagger_rounds < 0 or not 0 <= args.expert_share <= 1:
        p.error("--dagger-rounds must be 0 or more and --expert-share in [0, 1]")
    if args.image_size is not None and args.image_size < 1:  # which sizes a vision takes, its family says
        p.error(f"--image-size must be 1 or more, got {args.image_size}")
    if args.init is not None and not (args.init / "model.safetensors").is_file():
        p.error(f"--init {args.init}: no model.safetensors there (train one first, or leave --init out)")
    ws = WORKSTATION_SETUP[args.workstation]
    args.tasks = args.tasks.split(",") if args.tasks else list(ws["tasks"])
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    t0 = time.time()
    init = load_bundle(args.init) if args.init else None
    try:  # the family refuses an --image-size its vision cannot take
        model = init.model if init else new_model(args)
    except BadInputError as e:
        p.error(str(e))
    demos = collect_demos(args.tasks, args.episodes, model.cfg.chunk_size, image_size(model), ws["cameras"],
                          seed=args.seed, chunk_offset=args.chunk_offset, workers=args.workers, workstation=args.workstation,
                          on_episode=lambda i, n: print(f"\rdemos {i}/{n}", end="", flush=True))
    print(f"\n{len(demos.state)} frames in {time.time() - t0:.0f} s", flush=True)
    if init:  # keep the checkpoint's normaliser: its weights were trained in those units
        norm = init.normalizer
        stats = {k: norm.stats[k] for k in ("observation.state", "action")}
    else:
        stats = {"observation.state": quantile_stats(demos.state), "action": quantile_stats(demos.actions)}
        norm = Normalizer(stats, {"observation.state": "QUANTILES", "action": "QUANTILES"})

    def log(step: int, loss: float) -> None:
        if step % 200 == 0:
            print(f"step {step} loss {loss:.4f} ({time.time() - t0:.0f} s)", flush=True)

    stats_lerobot = {k: {s: torch.from_numpy(v) for s, v in d.items()} for k, d in stats.items()}
    if init:
        card = args.init / "training.json"  # a checkpoint trained elsewhere may have none
        meta = {"init": str(args.init), "base": json.loads(card.read_text()) if card.is_file() else None}
    else:
        meta = base_training(args, model, demos, norm, log)
    meta.update({"config": model.cfg.name, "workstation": args.workstation, "tasks": args.tasks, "episodes_per_task": args.episodes, "frames": int(len(demos.state)),
                 "dart_noise": NOISE, "chunk_offset": args.chunk_offset, "seed": args.seed, "torch": torch.__version__})
    if args.dagger_rounds and not init:  # the base policy too, to measure what the rounds add closed-loop
        export_embedded(model, stats_lerobot, args.out.with_name(f"{args.out.name}-round0"), meta=meta,
                        **robot_sizes(args.workstation))
    if args.dagger_rounds:
        meta["dagger"] = dagger(args, model, demos, norm, stats_lerobot, log, meta)
    meta["seconds"] = time.time() - t0  # the whole training, wall clock: demonstrations, rounds, steps
    export_embedded(model, stats_lerobot, args.out, meta=meta, **robot_sizes(args.workstation))
    if args.eval_episodes > 0:
        meta["dense_success"] = evaluate(args.out, args.eval_episodes, workstation=args.workstation, tasks=args.tasks)
        meta["eval_episodes_per_task"] = args.eval_episodes
        (args.out / "training.json").write_text(json.dumps(meta, indent=2))
    print(json.dumps(meta, indent=2))


if __name__ == "__main__":
    main()
