"""A checkpoint LeRobot 0.6.1 wrote, with relative actions, through the user's-robot path as typed:
serve --record (an openpi-protocol client sending native 96×128 frames) → build-pack → inspect → validate →
serve --pack. The caches reuse the model's internals, never a reference's chunk: a cached call's chunk is this
call's model output made absolute with this call's state, like a dense call's."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from runtime.pi05.family import TINY_TOKENIZER
from tests.cli.test_first_hour import _json, _serve
from tests.cli.test_bf16_path import _stop

FIXTURE = Path(__file__).parents[1] / "fixtures" / "lerobot06" / "pi05_rel_1arm"
MODEL = ("--config", "tiny", "--tokenizer", str(TINY_TOKENIZER))


def _episodes(port: int, recording: bool, episodes: int = 3, calls: int = 4) -> list[tuple[dict, np.ndarray, bool]]:
    """Episodes of the fixture's frames and states, jittered per call; → (observation, actions, pack hit) per call."""
    from runtime.client import WebsocketPolicy

    info = json.loads((FIXTURE / "golden.json").read_text())
    g = load_file(str(FIXTURE / "golden.safetensors"))
    rng = np.random.default_rng(0)
    client = WebsocketPolicy(f"ws://127.0.0.1:{port}")
    out = []
    for e in range(episodes):
        client.reset()
        for c in range(calls):
            frame = g["0.frame.front"].astype(np.int16) + rng.integers(-3, 4, g["0.frame.front"].shape)
            wire = {"observation/images/front": np.clip(frame, 0, 255).astype(np.uint8),
                    "observation/state": (g["0.state"] + 0.02 * c + 0.01 * rng.standard_normal(7)).astype(np.float32),
                    "prompt": info["cases"][0]["task"]}
            reply = client.infer(wire)
            out.append((wire, reply["actions"], bool((reply.get("rmuscle") or {}).get("hit"))))
        assert client.end_episode(True)["episode_end"]["recorded"] is recording
    client.close()
    return out


def test_a_relative_action_checkpoint_from_lerobot_06_serves_records_builds_and_validates(tmp_path):
    ckpt = tmp_path / "lr06"
    shutil.copytree(FIXTURE / "checkpoint", ckpt)
    proc, port = _serve("--dense", "--model", str(ckpt), *MODEL, "--record", "served", cwd=tmp_path)
    try:
        from runtime.client import WebsocketPolicy

        meta = WebsocketPolicy(f"ws://127.0.0.1:{port}").metadata
        fmt = meta["lerobot_format"]
        assert (fmt["version"], fmt["state_prompt"], fmt["embedding"]) == ("0.6", "unpadded", "embed_tokens")
        assert fmt["relative_joints"] == [True] * 6 + [False]  # the gripper stays absolute
        dense = _episodes(port, recording=True)
    finally:
        _stop(proc)
    wire, actions, _ = dense[0]
    assert actions.shape == (10, 7) and np.isfinite(actions).all()

    built, _ = _json("build-pack", "served", "--out", "pack", "--preset", "default", cwd=tmp_path)
    assert built["model"] == str(ckpt.resolve())
    shown, _ = _json("inspect", "pack", cwd=tmp_path)
    assert shown["lerobot_format"]["version"] == "0.6" and shown["lerobot_format"]["relative_joints"][-1] is False
    report, _ = _json("validate", "pack", "--fidelity-calls", "2", "--min-entries", "1", cwd=tmp_path)
    assert report["ok"], [c for c in report["checks"] if not c["ok"]]
    assert next(c for c in report["checks"] if c["name"] == "compatibility")["ok"]

    proc, port = _serve("--pack", "pack", "--model", str(ckpt), *MODEL, "--calibrate", "off", cwd=tmp_path)
    try:
        cached = _episodes(port, recording=False)
    finally:
        _stop(proc)
    # same observations, same seeded noise: cached chunks stay within the validated fidelity of the dense ones
    assert sum(hit for *_, hit in cached) >= len(cached) // 2  # the pack served most calls
    gap = max(float(np.abs(a - b).max()) for (_, a, _), (_, b, _) in zip(dense, cached))
    spread = max(float(np.abs(a).max()) for _, a, _ in dense)
    assert gap < 0.02 * spread, (gap, spread)  # measured: 0.001 against actions up to 2.5


@pytest.mark.parametrize("flag", ["0.7", "latest"])
def test_a_bad_lerobot_version_flag_is_refused_before_anything_loads(flag, tmp_path):
    from tests.cli.test_first_hour import _refused, _rmuscle

    line = _refused(_rmuscle("serve", "--dense", "--model", str(FIXTURE / "checkpoint"), *MODEL,
                             "--lerobot-version", flag, "--port", "0"))
    assert f"--lerobot-version {flag!r}: choose one of 0.4, 0.5, 0.6" in line


def test_a_dataset_lerobot_061_wrote_profiles_builds_and_validates(tmp_path):
    """Its language annotations and depth video are left unread, each said once; the prompt is the frame's task,
    as LeRobot 0.6.1's pi05 makes it (a subtask annotation on episode 0 does not change it)."""
    data = Path(__file__).parents[1] / "fixtures" / "lerobot06" / "dataset"
    shutil.copytree(data, tmp_path / "ds")
    shutil.copytree(Path(__file__).parents[1] / "fixtures" / "lerobot06" / "pi05_abs_1arm" / "checkpoint",
                    tmp_path / "ckpt")
    model = ("--model", "ckpt", *MODEL)
    built, _ = _json("build-pack", "ds", "--out", "pack", "--preset", "default", *model, cwd=tmp_path)
    assert built["entries"] == 4 and built["episodes"] == 2
    unread = [n for n in built["notes"] if "left unread" in n]
    assert len(unread) == 2 and any(n.startswith("observation.images.front_depth left unread: a depth video") for n in unread)
    assert any(n.startswith("language_persistent left unread") and "task" in n for n in unread)
    shown, _ = _json("inspect", "pack", cwd=tmp_path)
    assert shown["instructions"] == ["pick up the red cube"] and shown["cameras"] == ["front"]
    # random frames from two episodes retrieve each other poorly: the share check is not what this tests
    report, _ = _json("validate", "pack", "--fidelity-calls", "2", "--min-entries", "1", "--min-retrieval-share", "0",
                      cwd=tmp_path)
    assert report["ok"], [c for c in report["checks"] if not c["ok"]]
    prof, _ = _json("profile", "ds", "--out", "profile.json", "--fidelity-calls", "1", *model, cwd=tmp_path)
    assert (tmp_path / "profile.json").is_file() and prof


def test_learn_grows_a_pack_for_a_relative_action_checkpoint(tmp_path):
    """serve --pack-dir --learn on it: the learner's build-pack and validate children get its --config, --tokenizer
    (and --lerobot-version when given); the learned pack then serves its instruction."""
    from builders.serving import ServeOptions, assemble
    from runtime.server import BackgroundServer, ServerConfig

    ckpt = tmp_path / "lr06"
    shutil.copytree(FIXTURE / "checkpoint", ckpt)
    (tmp_path / "packs").mkdir()
    events = []
    opts = ServeOptions(model=str(ckpt), config="tiny", tokenizer=TINY_TOKENIZER, pack_dir=tmp_path / "packs",
                        learn=True, lerobot_version="0.6", dtype="float32")
    assert opts.model_args()[-4:-2] == ["--lerobot-version", "0.6"]
    serving = assemble(opts, ServerConfig(port=0), on_learn=events.append)
    try:
        with BackgroundServer(serving.server) as bg:
            first = _episodes(bg.server.bound_port, recording=True, episodes=2)
            assert not any(hit for *_, hit in first)  # no pack serves the instruction yet
            serving.recorder.flush()
            assert serving.learner.idle.wait(300)
            assert [(e.version, e.ok) for e in events][:1] == [(1, True)], [e.__dict__ for e in events]
            later = _episodes(bg.server.bound_port, recording=True, episodes=1)
            assert any(hit for *_, hit in later)
    finally:
        serving.close()
