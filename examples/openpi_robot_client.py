"""A robot-side process: an unmodified openpi-client drives the workstation through a server.

Runs in its own environment (openpi-client pins numpy < 2; rMuscle needs numpy >= 2), as a
robot's process would. Usage: PYTHONPATH=. python examples/openpi_robot_client.py HOST PORT TASK SEED [API_KEY]
Prints one JSON summary line.
"""

import json
import sys

import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from builders.workstation import StationConfig, Workstation, task


def main() -> None:
    host, port, task_name, seed = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
    api_key = sys.argv[5] if len(sys.argv) > 5 else None
    policy = WebsocketClientPolicy(host=host, port=port, api_key=api_key)
    meta = policy.get_server_metadata()
    spec = meta["observation_spec"]
    cams = tuple(k.split("/")[-1] for k in spec if k.startswith("observation/images/"))
    size = spec[f"observation/images/{cams[0]}"]["shape"][0]
    chunk = meta["action_spec"]["shape"][0]
    st = Workstation(StationConfig(task=task_name, image_size=size, cameras=cams, max_steps=120))
    obs = st.reset(seed, seed % 4)
    calls, steps, shapes, refs = 0, 0, set(), []
    done = False
    while not done:
        wire = {f"observation/images/{c}": obs["images"][c] for c in cams}
        wire["observation/state"] = obs["state"].astype(np.float32)
        wire["prompt"] = task(task_name).instruction
        reply = policy.infer(wire)
        calls += 1
        actions = np.asarray(reply["actions"])
        shapes.add(tuple(actions.shape))
        refs.append(reply.get("rmuscle", {}).get("reference"))
        for a in actions[:chunk]:
            obs, done = st.step(a)
            steps += 1
            if done or st.success():
                done = True
                break
    print(json.dumps({"calls": calls, "steps": steps, "shapes": sorted(shapes), "metadata_keys": sorted(meta),
                      "server_timing": sorted(reply["server_timing"]), "policy_timing": sorted(reply["policy_timing"]),
                      "refs": refs, "success": bool(st.success())}))


if __name__ == "__main__":
    main()
