"""A robot-side process: an unmodified openpi-client drives the workstation through a server.

Runs in its own environment (openpi-client pins numpy < 2; rMuscle needs numpy >= 2), as a
robot's process would. Prints one JSON summary line.

    PYTHONPATH=. python examples/openpi_robot_client.py HOST PORT TASK SEED [API_KEY]
        [--episodes N] [--report] [--native HxW] [--chunk-seconds S]

--report sends each episode's outcome as `{"episode_end": {"success": …}}` (openpi-client's
`infer` sends any dict), which a `serve --record` server stores with the episode. --native sends
camera frames at that size (real cameras: 480x640), which the server resizes with padding.
"""

import argparse
import json
import time

import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from builders.workstation import StationConfig, Workstation, task


def run_episode(policy, meta: dict, task_name: str, seed: int, native: tuple[int, int] | None, chunk_seconds: float):
    spec = meta["observation_spec"]
    cams = tuple(k.split("/")[-1] for k in spec if k.startswith("observation/images/"))
    size = spec[f"observation/images/{cams[0]}"]["shape"][0]
    chunk = meta["action_spec"]["shape"][0]
    h, w = native or (size, size)
    st = Workstation(StationConfig(task=task_name, image_size=w, cameras=cams, max_steps=120))
    obs = st.reset(seed, seed % 4)
    calls, steps, shapes, refs, hits = 0, 0, set(), [], []
    done, reply = False, {}
    while not done:
        wire = {f"observation/images/{c}": obs["images"][c][(w - h) // 2:(w - h) // 2 + h] for c in cams}
        wire["observation/state"] = obs["state"].astype(np.float32)
        wire["prompt"] = task(task_name).instruction
        if calls == 0:
            wire["episode_start"] = True
        reply = policy.infer(wire)
        calls += 1
        actions = np.asarray(reply["actions"])
        shapes.add(tuple(actions.shape))
        stats = reply.get("rmuscle", {})
        refs.append(stats.get("reference"))
        hits.append(bool(stats.get("hit")))
        for a in actions[:chunk]:
            obs, done = st.step(a)
            steps += 1
            if chunk_seconds:
                time.sleep(chunk_seconds / chunk)  # the robot executing the chunk
            if done or st.success():
                done = True
                break
    return {"calls": calls, "steps": steps, "shapes": sorted(shapes), "refs": refs, "hits": hits,
            "success": bool(st.success()), "server_timing": sorted(reply.get("server_timing", {})),
            "policy_timing": sorted(reply.get("policy_timing", {}))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("host")
    p.add_argument("port", type=int)
    p.add_argument("task")
    p.add_argument("seed", type=int)
    p.add_argument("api_key", nargs="?")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--report", action="store_true", help="send each episode's outcome (episode_end)")
    p.add_argument("--native", help="camera frames at HxW instead of the model's size")
    p.add_argument("--chunk-seconds", type=float, default=0.0, help="time the robot takes to execute a chunk")
    args = p.parse_args()
    native = tuple(int(v) for v in args.native.split("x")) if args.native else None
    policy = WebsocketClientPolicy(host=args.host, port=args.port, api_key=args.api_key)
    meta = policy.get_server_metadata()
    episodes, acks = [], []
    for e in range(args.episodes):
        ep = run_episode(policy, meta, args.task, args.seed + e, native, args.chunk_seconds)
        if args.report:
            acks.append(policy.infer({"episode_end": {"success": ep["success"]}}))
        episodes.append(ep)
    first = episodes[0]
    print(json.dumps({**first, "metadata_keys": sorted(meta), "episodes": episodes,
                      "acks": [a.get("episode_end") for a in acks]}))


if __name__ == "__main__":
    main()
