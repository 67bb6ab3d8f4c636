"""One robot for `python -m profiling.bench serve --load`: an unmodified openpi-client session.

    python profiling/load_client.py HOST PORT CALLS_DIR --calls 200 [--go FILE] [--connections N]

Replays the observations in CALLS_DIR (calls.json + calls.npz, written by the benchmark) in order,
a new episode each time they wrap around, and prints one JSON line: per-call latency, errors and
hits. `--connections N` instead opens N connections one after another, one call each, and closes
them (what RSS is measured against). Needs only numpy and openpi-client, so it runs in the client's
own environment.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy


def load_calls(d: Path) -> list[dict]:
    manifest = json.loads((d / "calls.json").read_text())
    arrays = np.load(d / "calls.npz", allow_pickle=False)
    return [{k: (arrays[v] if isinstance(v, str) and v in arrays.files else v) for k, v in call.items()}
            for call in manifest["calls"]]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("host")
    p.add_argument("port", type=int)
    p.add_argument("calls_dir", type=Path)
    p.add_argument("--calls", type=int, default=200)
    p.add_argument("--go", type=Path, default=None, help="wait until this file exists, so sessions start together")
    p.add_argument("--connections", type=int, default=0)
    args = p.parse_args()
    calls = load_calls(args.calls_dir)
    if args.connections:
        errors = 0
        for i in range(args.connections):
            client = WebsocketClientPolicy(args.host, args.port)
            try:
                client.infer({**calls[i % len(calls)], "episode_start": True})
            except RuntimeError:
                errors += 1
            client._ws.close()  # openpi-client 0.1.2 has no close(); a robot process exiting does this
        print(json.dumps({"connections": args.connections, "errors": errors}))
        return
    client = WebsocketClientPolicy(args.host, args.port)
    while args.go is not None and not args.go.exists():
        time.sleep(0.005)
    ms, errors, hits, first_error = [], 0, 0, None
    for i in range(args.calls):
        obs = {**calls[i % len(calls)], "episode_start": i % len(calls) == 0}
        t = time.perf_counter()
        try:
            reply = client.infer(obs)
            hits += bool(reply.get("rmuscle", {}).get("hit"))
        except RuntimeError as exc:
            errors += 1
            first_error = first_error or str(exc)[-300:]
        ms.append(1e3 * (time.perf_counter() - t))
    client._ws.close()
    print(json.dumps({"pid": os.getpid(), "ms": ms, "errors": errors, "hits": hits, "first_error": first_error}))


if __name__ == "__main__":
    main()
