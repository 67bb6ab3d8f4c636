"""Training a small π0.5-architecture policy on scripted-expert demonstrations (our model code,
flow-matching loss, the expert's real adaRMS time conditioning), and exporting it in LeRobot's
layout with its tokenizer and normaliser statistics.

Each frame of an expert episode is one sample: the observation at step t and the expert's next
`chunk` actions (the last action repeated past the end). States and actions are normalised to
[-1, 1] with per-dimension 1st/99th percentiles (LeRobot's QUANTILES mode).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from builders.workstation import SPEED, ScriptedExpert, Workstation, station_config
from runtime.policy import EMBEDDED_CAMERAS
from runtime.family import family_of_model


NOISE = 0.35  # the largest DART noise, as a fraction of each joint's speed limit
# The largest chunk offset (rad, or lift units): a policy predicts a whole chunk at once, so its errors
# are offsets of the chunk's targets that last the chunk (a cached call's error looks the same). 0.25
# rather than 0.1 narrowed Default's closed-loop gap (docs/benchmark_history.md, embedded).
CHUNK_OFFSET = 0.25
MW_COLLECT_STEPS = 250  # a Meta-World demonstration's step cap (the expert needs 40-140)
OFFSET_JOINTS = np.array([1, 1, 1, 1, 0, 0, 0], np.float32)  # base, shoulder, wrist, lift; never the gripper


@dataclass
class Demos:
    images: dict[str, np.ndarray]  # camera → uint8 [N, H, W, 3]
    state: np.ndarray  # [N, D]
    actions: np.ndarray  # [N, C, D]
    task: np.ndarray  # [N] index into `instructions`
    instructions: list[str]


def collect_demos(tasks: list[str], episodes_per_task: int, chunk: int, image_size: int = 56,
                  cameras: tuple[str, ...] = EMBEDDED_CAMERAS, seed: int = 0, noise: float = NOISE,
                  chunk_offset: float = CHUNK_OFFSET, on_episode: Callable[[int, int], None] | None = None,
                  workers: int = 1, workstation: str = "synthetic") -> Demos:
    """DART-style demonstrations: the robot executes the expert's action plus joint noise (a third of
    the episodes clean, the rest at a per-episode scale up to `noise` x the joint speed limit; the
    gripper is never perturbed), and every frame is labelled with the clean expert's chunk from the
    state actually reached — so the policy sees how to recover from its own small errors. Noisy
    episodes also offset the expert's targets for half of their chunks (a Gaussian offset per chunk,
    up to `chunk_offset`), the way a wrong predicted chunk displaces the arm.

    `workers` > 1 runs episodes in that many processes (started by spawn: a calling script needs
    the `if __name__ == "__main__":` guard); the result is the same, bit for bit."""
    return _collect(_Episodes(tuple(tasks), chunk, image_size, tuple(cameras), noise, chunk_offset, seed * 1_000_003,
                              workstation=workstation), episodes_per_task, on_episode, workers)


def collect_on_policy(policy_for: Callable[[str], object], tasks: list[str], episodes_per_task: int, chunk: int,
                      image_size: int = 56, cameras: tuple[str, ...] = EMBEDDED_CAMERAS, seed: int = 0,
                      noise: float = NOISE, chunk_offset: float = CHUNK_OFFSET, expert_share: float = 0.25,
                      on_episode: Callable[[int, int], None] | None = None, workers: int = 1,
                      workstation: str = "synthetic") -> Demos:
    """DAgger: a policy drives (`policy_for(task)` → anything with `infer(Observation,
    episode_start=)`), executing each predicted chunk whole, with `collect_demos`' noise and chunk
    offsets; every frame is labelled with the expert's chunk from the state reached. A share of the
    chunks is the expert's own (DAgger's β), so episodes reach the task's later phases even where the
    policy stalls. The policy's chunks put the arm in the states its own errors lead to — those a
    cached policy's approximations reach too — and the labels say how to recover from them.

    Seeds are disjoint from `collect_demos`' and from the evaluation's. With `workers` > 1,
    `policy_for` must pickle (e.g. `profiling.baselines.PolicyFactory`): each worker process makes
    its own policies, one per task family, and keeps them for all its episodes."""
    return _collect(_Episodes(tuple(tasks), chunk, image_size, tuple(cameras), noise, chunk_offset,
                              5_000_000 + seed * 1_000_003, policy_for, expert_share, workstation),
                    episodes_per_task, on_episode, workers)


@dataclass
class _Episodes:
    """One collection's settings → `run(ti, e)`: episode e of task family ti, as per-frame arrays.
    Without `policy_for` the expert drives closed-loop; with it, the policy does (DAgger)."""
    tasks: tuple[str, ...]
    chunk: int
    image_size: int
    cameras: tuple[str, ...]
    noise: float
    chunk_offset: float
    seed_base: int
    policy_for: Callable[[str], object] | None = None
    expert_share: float = 0.25
    workstation: str = "synthetic"

    def __post_init__(self):
        self.policies: dict[str, object] = {}  # one per task family, made when its first episode starts

    def instructions(self) -> list[str]:
        return [station_config(self.workstation, t).instruction for t in self.tasks]

    def run(self, ti: int, e: int) -> dict | None:
        name, chunk = self.tasks[ti], self.chunk
        ep_seed = self.seed_base + ti * 100_000 + e
        cfg = station_config(self.workstation, name, image_size=self.image_size, cameras=self.cameras,
                             max_steps=MW_COLLECT_STEPS if self.workstation == "metaworld" else None)
        rng = np.random.default_rng(ep_seed)
        scale = 0.0 if e % 3 == 0 else rng.uniform(0.3, 1.0) * self.noise
        offset_sigma, execute = self._perturbation(cfg, scale)
        offset = np.zeros_like(offset_sigma)
        station = cfg.make()
        try:
            obs = station.reset(ep_seed, e % 4)  # Meta-World: the seed decides the region
            expert = station.expert()
            drive = self._driver(name, ep_seed) if self.policy_for else None
            frames = {"images": {c: [] for c in self.cameras}, "state": [], "actions": []}
            while station.t < cfg.max_steps and not station.success():
                for c in self.cameras:
                    frames["images"][c].append(obs["images"][c])
                frames["state"].append(obs["state"])
                frames["actions"].append(expert.chunk(chunk))
                if scale and station.t % chunk == 0:
                    offset = rng.normal(0, 1, offset_sigma.shape) * offset_sigma * (rng.random() < 0.5)
                target = expert.action() if drive is None else drive(station, obs, expert)
                obs, _ = station.step(execute(station, target, offset, rng).astype(np.float32))
        finally:
            station.close()
        if not frames["state"]:  # the scene started solved: nothing to learn from
            return None
        return {"images": {c: np.stack(v) for c, v in frames["images"].items()}, "state": np.stack(frames["state"]),
                "actions": np.stack(frames["actions"]), "task": np.full(len(frames["state"]), ti)}

    def _perturbation(self, cfg, scale: float) -> tuple[np.ndarray, Callable]:
        """The workstation's DART noise at `scale`: the chunk offsets' sigma, and the executed action from a
        target, an offset and the generator. Synthetic: joint targets, the joints' speed limits, the gripper
        unperturbed. Meta-World, whose actions are end-effector velocities in [-1, 1]: the xyz perturbed, the
        gripper not; episodes stop at success or MW_COLLECT_STEPS (a lost noisy episode teaches little after that)."""
        if self.workstation == "metaworld":
            xyz = np.array([1, 1, 1, 0], np.float64)
            sigma = scale * xyz
            return (scale * self.chunk_offset * xyz,
                    lambda station, target, offset, rng: np.clip(target + offset + rng.normal(0, 1, 4) * sigma, -1, 1))
        speed = np.tile(SPEED, cfg.arms)
        sigma = scale * speed * np.tile([1, 1, 1, 1, 1, 1, 0], cfg.arms)
        offset_sigma = (scale / self.noise if self.noise else 0.0) * self.chunk_offset * np.tile(OFFSET_JOINTS, cfg.arms)

        def execute(station, target, offset, rng):
            return station.q + np.clip(target + offset - station.q, -speed, speed) + rng.normal(0, 1, speed.shape) * sigma
        return offset_sigma, execute

    def _driver(self, name: str, ep_seed: int) -> Callable:
        from runtime.observation import Observation

        if name not in self.policies:
            self.policies[name] = self.policy_for(name)
        policy, chunk, share = self.policies[name], self.chunk, self.expert_share
        pick = np.random.default_rng(ep_seed + 7)
        state = {"chunk": None, "first": True}

        def drive(station: Workstation, obs: dict, expert: ScriptedExpert) -> np.ndarray:
            if station.t % chunk == 0:
                if pick.random() < share:
                    state["chunk"] = expert.chunk(chunk)
                else:
                    # Background work queued by the last call gets the chunk's execution time (as in
                    # deployment); waiting for it here, not right after that call, lets it overlap the
                    # expert's labelling and the physics of the steps between (the same cache state at
                    # this call, unless the work ran past the bound either way).
                    policy.settle()
                    out = policy.infer(Observation(obs["images"], obs["state"], obs["task"]), episode_start=state["first"])
                    state["chunk"] = np.asarray(out["actions"], np.float32)
                    state["first"] = False  # the policy's first call of the episode starts it
            return state["chunk"][station.t % chunk]
        return drive

    def close(self) -> None:
        for policy in self.policies.values():
            policy.close()
        self.policies.clear()


_BATCH = 5  # episodes per job sent to a worker process: progress stays live, transfers stay small
_worker_episodes: dict = {}  # in a worker process: its _Episodes per collection, kept between jobs


def _worker_start() -> None:
    import torch

    torch.set_num_threads(1)  # the workers share the cores: one thread each, the same numerics in each


def _run_batch(episodes: _Episodes, jobs: list[tuple[int, int]]) -> list[dict | None]:
    key = (episodes.seed_base, episodes.tasks, episodes.policy_for)  # the same collection as an earlier job
    episodes = _worker_episodes.setdefault(key, episodes)
    return [episodes.run(ti, e) for ti, e in jobs]


def _collect(episodes: _Episodes, episodes_per_task: int, on_episode: Callable[[int, int], None] | None,
             workers: int) -> Demos:
    """Every task family's episodes, in order, in this process or in `workers` processes."""
    jobs = [(ti, e) for ti in range(len(episodes.tasks)) for e in range(episodes_per_task)]
    results: list[dict | None] = []
    if workers <= 1:
        try:
            for k, (ti, e) in enumerate(jobs):
                results.append(episodes.run(ti, e))
                if on_episode:
                    on_episode(k + 1, len(jobs))
        finally:
            episodes.close()
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        batches = [jobs[i: i + _BATCH] for i in range(0, len(jobs), _BATCH)]
        parts: list[list[dict | None] | None] = [None] * len(batches)
        # spawn: a forked child of a process that has run torch can deadlock in its thread pools
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_start) as pool:
            futures = {pool.submit(_run_batch, episodes, b): k for k, b in enumerate(batches)}
            done = 0
            for f in as_completed(futures):
                parts[futures[f]] = f.result()
                done += len(batches[futures[f]])
                if on_episode:
                    on_episode(done, len(jobs))
        results = [r for part in parts for r in part]
    results = [r for r in results if r is not None]
    cams = episodes.cameras
    return Demos({c: np.concatenate([r["images"][c] for r in results]) for c in cams},
                 np.concatenate([r["state"] for r in results]).astype(np.float32),
                 np.concatenate([r["actions"] for r in results]).astype(np.float32),
                 np.concatenate([r["task"] for r in results]), episodes.instructions())


def concat_demos(*parts: Demos) -> Demos:
    if any(p.instructions != parts[0].instructions for p in parts):
        raise ValueError("demonstrations to join must share their task list")
    return Demos({c: np.concatenate([p.images[c] for p in parts]) for c in parts[0].images},
                 np.concatenate([p.state for p in parts]), np.concatenate([p.actions for p in parts]),
                 np.concatenate([p.task for p in parts]), parts[0].instructions)


def quantile_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    flat = x.reshape(-1, x.shape[-1])
    return {"q01": np.quantile(flat, 0.01, axis=0).astype(np.float32), "q99": np.quantile(flat, 0.99, axis=0).astype(np.float32),
            "mean": flat.mean(0).astype(np.float32), "std": flat.std(0).astype(np.float32),
            "min": flat.min(0).astype(np.float32), "max": flat.max(0).astype(np.float32)}


@dataclass
class TrainResult:
    steps: int
    seconds: float
    losses: list[float]


def train(model, demos: Demos, normalizer, tokenizer, steps: int, batch: int = 64, lr: float = 1e-3, seed: int = 0,
          time_budget_s: float | None = None, on_step: Callable[[int, float], None] | None = None,
          stop_after: int | None = None) -> TrainResult:
    """AdamW with warm-up and cosine decay over `steps`, on either model family's own loss: π0.5's flow
    loss with time ~ Beta(1.5, 1), X-VLA's (`XVLA.loss`, its time and noise draws from our generator).

    Training ends at `steps`, at `stop_after` steps, or when `time_budget_s` runs out, whichever
    comes first: `stop_after` repeats a run that a time budget cut short, on any machine."""
    import torch

    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    n = len(demos.state)
    loss_of = family_of_model(model).training_loss(model, demos, normalizer, tokenizer, g, tuple(demos.images))
    opt = torch.optim.AdamW(model.parameters(), lr=lr, betas=(0.9, 0.95), weight_decay=0.01)
    warm = max(1, steps // 20)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warm) * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, s / steps)))))
    model.train()
    losses, t0 = [], time.perf_counter()
    for step in range(steps):
        if step == stop_after or (time_budget_s is not None and time.perf_counter() - t0 > time_budget_s):
            break
        loss = loss_of(torch.from_numpy(rng.integers(0, n, batch)))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(loss.item())
        if on_step:
            on_step(step, losses[-1])
    model.eval()
    return TrainResult(len(losses), time.perf_counter() - t0, losses)






def export_embedded(model, normalizer_stats: dict, out: Path, action_dim: int, state_dim: int, meta: dict,
                    cameras: tuple[str, ...] = EMBEDDED_CAMERAS) -> Path:
    """LeRobot layout (config.json, model.safetensors, policy pre/post-processor files), the family's shipped
    tokenizer, and a training card."""
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    family_of_model(model).export(model, tmp, action_dim=action_dim, state_dim=state_dim, cameras=cameras,
                                  normalizer_stats=normalizer_stats)
    (tmp / "training.json").write_text(json.dumps(meta, indent=2))
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out
