"""README's "Your robot" loop, with the synthetic workstation standing in for the robot.

    python examples/your_robot.py loop     # serve --dense --record → build-pack from the recording → serve it
    python examples/your_robot.py learn    # serve --pack-dir --learn: a new task goes from dense to cached
    python examples/your_robot.py compare  # packs from served recordings vs from `rmuscle record`, same seeds

`loop` runs the real commands (`rmuscle serve`, `build-pack`, `validate`) as a user would, with the
robot an unmodified openpi-client process (examples/openpi_robot_client.py, in its own
environment, made once in .venv-client). `learn` and `compare` measure (BENCHMARKS.md, "robot").
Every command prints one JSON object at the end; `--out` keeps the datasets and packs.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CLIENT = ROOT / ".venv-client" / "bin" / "python"


def client_python() -> Path:
    """The robot's environment: openpi-client 0.1.2 pins numpy < 2, so it lives apart (made once)."""
    if not CLIENT.exists():
        subprocess.run([sys.executable, "-m", "venv", str(CLIENT.parents[1])], check=True)
        subprocess.run([str(CLIENT), "-m", "pip", "install", "-q", "openpi-client==0.1.2", "typing_extensions"], check=True)
    return CLIENT


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(args: list[str], port: int, cwd: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "rmuscle_cli.main", "serve", *args, "--port", str(port)], cwd=cwd,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 120
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"rmuscle serve exited: {proc.communicate()[1][-500:]}")
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2).close()
            return proc
        except OSError:
            if time.monotonic() > deadline:
                raise RuntimeError("rmuscle serve did not start") from None
            time.sleep(0.2)


def _stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)  # the recorder writes what it holds, then the server exits 0
    proc.wait(120)


def _robot(port: int, task: str, seed: int, episodes: int, *flags: str) -> list[dict]:
    r = subprocess.run([str(client_python()), str(ROOT / "examples" / "openpi_robot_client.py"), "127.0.0.1", str(port),
                        task, str(seed), "--episodes", str(episodes), *flags], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])["episodes"]


def _rmuscle(*args: str) -> dict:
    r = subprocess.run([sys.executable, "-m", "rmuscle_cli.main", *args, "--json"], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    if r.returncode not in (0, 1):
        raise RuntimeError(r.stderr.strip().splitlines()[-1])
    return json.loads(r.stdout)


def loop(out: Path, task: str, episodes: int, seed: int) -> dict:
    """The robot's own runs as the only source of references."""
    port = _port()
    serve = _serve(["--dense", "--record", str(out / "served")], port, out)
    try:
        dense = _robot(port, task, seed, episodes, "--report", "--native", "112x112")
    finally:
        _stop(serve)
    built = _rmuscle("build-pack", str(out / "served"), "--out", str(out / "pack.zarr"))
    checked = _rmuscle("validate", str(out / "pack.zarr"), "--min-entries", "1")
    serve = _serve(["--pack", str(out / "pack.zarr")], port, out)
    try:
        cached = _robot(port, task, seed, episodes, "--native", "112x112", "--chunk-seconds", "0.2")
    finally:
        _stop(serve)
    rate = lambda eps: float(np.mean([h for e in eps for h in e["hits"]]))  # noqa: E731
    return {"recorded_episodes": len(dense), "successes": sum(e["success"] for e in dense), "pack_entries": built["entries"],
            "pack_notes": built["notes"], "validate_ok": checked["ok"], "validate_warnings": checked["warnings"],
            "hit_rate_dense_run": rate(dense), "hit_rate_from_recording": rate(cached),
            "success_from_recording": sum(e["success"] for e in cached) / len(cached)}


def learn(out: Path, task: str, episodes: int, seed: int, chunk_seconds: float) -> dict:
    """The paper's dynamic update: per episode, the pack version served, hit rate and latency."""
    from builders.rollout import PolicyActor, run_episode
    from builders.serving import ServeOptions, assemble
    from builders.workstation import StationConfig
    from runtime.client import WebsocketPolicy
    from runtime.policy import embedded_bundle
    from runtime.server import BackgroundServer, ServerConfig

    bundle = embedded_bundle()
    (out / "packs").mkdir(parents=True, exist_ok=True)
    events = []
    serving = assemble(ServeOptions(pack_dir=out / "packs", learn=True), ServerConfig(port=0), on_learn=events.append)
    station = StationConfig(task=task, image_size=bundle.cfg.vision.image_size, cameras=bundle.spec.cameras)
    step = chunk_seconds / bundle.cfg.chunk_size
    rows = []
    with BackgroundServer(serving.server) as bg:
        for e in range(episodes):
            client = WebsocketPolicy(bg.url)
            ep = run_episode(station, PolicyActor(client), seed + e, e % 4, bundle.cfg.chunk_size, keep_frames=False,
                             on_step=lambda t: time.sleep(step))
            client.end_episode(ep.success)
            client.close()
            info = [i["rmuscle"] for i in ep.call_info]
            rows.append({"episode": e, "region": e % 4, "success": bool(ep.success), "calls": ep.calls,
                         "pack": info[0]["pack"], "hit_rate": float(np.mean([i["hit"] for i in info])),
                         "latency_median_ms": float(np.median(ep.call_ms[1:] or ep.call_ms))})
            serving.recorder.flush()
            serving.learner.idle.wait(600)  # between episodes the scene is reset; a new version may come in
    serving.close()
    return {"episodes": rows, "versions": [{"version": ev.version, "ok": ev.ok, "admitted": ev.admitted,
                                            "seconds": ev.seconds, "reason": ev.reason} for ev in events]}


def compare(out: Path, episodes: int, tasks: tuple[str, ...]) -> dict:
    """Closed-loop success of Default over a pack built from a served recording and over one built
    from `rmuscle record` with the same reference episodes (seeds, regions, policy, flow noise)."""
    from builders.build_pack import build_pack
    from builders.record import RecordSettings, record
    from builders.rollout import PolicyActor, run_episode
    from builders.serving import ServeOptions, assemble
    from profiling.evaluate import REFS_PER_REGION
    from profiling.sweep import mcnemar, sweep
    from runtime.client import WebsocketPolicy
    from runtime.pack import open_pack
    from runtime.policy import embedded_bundle
    from runtime.server import BackgroundServer, ServerConfig

    bundle = embedded_bundle()
    result = {}
    for task in tasks:
        s = RecordSettings(task=task, policy="embedded", episodes_per_region=REFS_PER_REGION, regions=4, seed=7,
                           image_size=bundle.cfg.vision.image_size, cameras=bundle.spec.cameras,
                           n_action_steps=bundle.cfg.chunk_size)
        record(out / f"{task}-record", s, overwrite=True)
        build_pack(out / f"{task}-record", str(out / f"{task}-record.zarr"), bundle, preset="slow", overwrite=True)
        serving = assemble(ServeOptions(dense=True, record=out / f"{task}-served", seed=s.seed), ServerConfig(port=0))
        with BackgroundServer(serving.server) as bg:
            client = WebsocketPolicy(bg.url)
            for region, ep_seed in s.plan():  # the same reference episodes, driven through the server
                client.reset()
                ep = run_episode(s.station(), PolicyActor(client), ep_seed, region, s.n_action_steps, keep_frames=False)
                client.end_episode(ep.success)
            client.close()
        serving.close()
        build_pack(out / f"{task}-served", str(out / f"{task}-served.zarr"), bundle, preset="slow", overwrite=True)
        packs = {"record": open_pack(out / f"{task}-record.zarr"), "served": open_pack(out / f"{task}-served.zarr")}
        runs = {name: sweep(bundle, p, task, episodes, ("rmuscle_default",))["rmuscle_default"] for name, p in packs.items()}
        result[task] = {name: {"success_rate": r.successes / r.episodes, "hit_rate": r.hit_rate,
                               "entries": packs[name].num_entries, "outcomes": r.outcomes} for name, r in runs.items()}
        result[task]["served_vs_record"] = mcnemar(runs["record"].outcomes, runs["served"].outcomes)
    pooled = {name: [o for t in tasks for o in result[t][name]["outcomes"]] for name in ("record", "served")}
    result["pooled"] = {"record": float(np.mean(pooled["record"])), "served": float(np.mean(pooled["served"])),
                        "served_vs_record": mcnemar(pooled["record"], pooled["served"]), "episodes": len(pooled["record"])}
    return result


def plot_learn(res: dict, path: Path) -> Path:
    """Hit rate per episode, coloured by the pack version that served it (latency is in the table: the
    tiny model's calls are too small for the caches to save time on them)."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    rows = res["episodes"]
    versions = [r["pack"] or "no pack: dense" for r in rows]
    names = list(dict.fromkeys(versions))
    palette = ["#bbbbbb", "#4c72b0", "#55a868", "#c44e52", "#8172b2", "#ccb974", "#64b5cd", "#937860"]
    colors = {n: palette[i % len(palette)] for i, n in enumerate(names)}
    fig = Figure(figsize=(7.2, 3.4), dpi=110)
    ax = fig.subplots()
    ax.bar(range(len(rows)), [100 * r["hit_rate"] for r in rows], color=[colors[v] for v in versions])
    ax.set_xticks(range(len(rows)), [f"{r['episode']}\nr{r['region']}" for r in rows], fontsize=7)
    ax.set_xlabel("episode (and workspace region) of a task no pack served at the start")
    ax.set_ylabel("calls served from the pack (%)")
    ax.set_ylim(0, 105)
    ax.legend(handles=[Patch(color=colors[n], label=n) for n in names], fontsize=7, loc="upper left")
    ax.set_title("serve --pack-dir --learn: successful episodes become pack versions", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("loop", "learn", "compare"))
    p.add_argument("--task", default="bottle_to_pad")
    p.add_argument("--episodes", type=int, default=None, help="loop 4, learn 10, compare 50 per family")
    p.add_argument("--seed", type=int, default=40)
    p.add_argument("--chunk-seconds", type=float, default=0.2, help="learn: the robot's time to execute a chunk")
    p.add_argument("--out", type=Path, default=None, help="keep datasets and packs here (default: a temporary folder)")
    p.add_argument("--plot", type=Path, default=ROOT / "docs" / "learn_transition.png")
    args = p.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="rmuscle-your-robot-"))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        if args.what == "loop":
            res = loop(out, args.task, args.episodes or 4, args.seed)
        elif args.what == "learn":
            res = learn(out, args.task, args.episodes or 10, args.seed, args.chunk_seconds)
            res["plot"] = str(plot_learn(res, args.plot))
        else:
            res = compare(out, args.episodes or 50, ("bottle_to_pad", "stack_blocks", "handover"))
        res["seconds"] = time.perf_counter() - t0
        print(json.dumps(res, indent=2, default=str))
    finally:
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
