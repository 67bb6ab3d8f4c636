"""A new user's first hour, on tiny checkpoints of both families made by `rmuscle new-checkpoint`: each command
runs as a subprocess, as it is typed. A checkpoint of one's own; serving a robot whose cameras have other names;
datasets and packs that remember their model; failed checks that name their fix; refusals that come before
torch loads; choices said aloud; messages that name flags."""

from __future__ import annotations

import ast
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runtime.family import names
from tests.conftest import lerobot_dataset
from tests.cli.test_bf16_path import _serve as serve_process, _stop

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
FAMILIES = list(names())  # every registered family (runtime/family.py)


def _rmuscle(*args: str, cwd: Path | None = None, python_flags: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *python_flags, "-m", "rmuscle_cli.main", *args], cwd=cwd, env=ENV,
                          capture_output=True, text=True, timeout=600)


def _json(*args: str, cwd: Path | None = None) -> tuple[dict, str]:
    r = _rmuscle(*args, "--json", cwd=cwd)
    assert r.returncode == 0, (args, r.stderr[-3000:])
    return json.loads(r.stdout), r.stderr


def _refused(r: subprocess.CompletedProcess, code: int = 2) -> str:
    """A refusal: the exit code, and one line on stderr."""
    lines = r.stderr.strip().splitlines()
    assert r.returncode == code and len(lines) == 1 and lines[0].startswith("rmuscle: error: "), (r.returncode, r.stderr)
    return lines[0]


def _failed_line(r: subprocess.CompletedProcess) -> str:
    """A check that failed: exit 1, its one-line report last on stderr (after what the command said it chose)."""
    assert r.returncode == 1, r.stderr[-2000:]
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("rmuscle: error: "), r.stderr[-2000:]
    return line


def _serve(*args: str, cwd: Path):
    return serve_process(list(args), cwd)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """One tiny checkpoint per family for the workstation's robot (its two cameras, 14 joints), made by the command."""
    d = tmp_path_factory.mktemp("first_hour")
    out = {}
    for family in FAMILIES:
        made, _ = _json("new-checkpoint", "--family", family, "--out", str(d / family), "--seed", "1")
        out[family] = Path(made["out"])
    return out


@pytest.mark.parametrize("family", FAMILIES)
def test_new_checkpoint_writes_lerobots_layout_for_your_robot(family, tmp_path):
    made, _ = _json("new-checkpoint", "--family", family, "--cameras", "top,wrist", "--state-dim", "8",
                    "--action-dim", "7", "--out", str(tmp_path / "ckpt"))
    ckpt = tmp_path / "ckpt"
    conf = json.loads((ckpt / "config.json").read_text())
    if family == "groot":  # Isaac-GR00T's layout: the robot's sizes live in the processor's files
        for f in ("model.safetensors", "processor_config.json", "statistics.json", "embodiment_id.json",
                  "tokenizer.json", "tokenizer_config.json"):
            assert (ckpt / f).is_file(), f
        assert conf["model_type"] == "Gr00tN1d6"
        emb = json.loads((ckpt / "processor_config.json").read_text())["processor_kwargs"]["modality_configs"]
        assert emb["new_embodiment"]["video"]["modality_keys"] == ["top", "wrist"]
        stats = json.loads((ckpt / "statistics.json").read_text())["new_embodiment"]
        assert len(stats["state"]["state"]["q01"]) == 8 and len(stats["action"]["action"]["q01"]) == 7
    else:
        for f in ("model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json", "tokenizer.json"):
            assert (ckpt / f).is_file(), f
        assert conf["type"] == family and conf["input_features"]["observation.state"]["shape"] == [8]
        assert {"observation.images.top", "observation.images.wrist"} <= set(conf["input_features"])
        assert conf["output_features"]["action"]["shape"] == [7]
    assert made["parameters"] > 0
    from runtime.policy import load_bundle

    bundle = load_bundle(str(ckpt))
    assert bundle.family == family and bundle.spec.cameras == ("top", "wrist")
    assert bundle.spec.state_dim == 8 and bundle.action_dim == 7
    assert "pass --overwrite" in _refused(_rmuscle("new-checkpoint", "--family", family, "--out", str(ckpt)))
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("mine")
    assert "holds no checkpoint" in _refused(_rmuscle("new-checkpoint", "--out", str(tmp_path / "notes"), "--overwrite"))
    assert (tmp_path / "notes" / "a.txt").read_text() == "mine"


@pytest.mark.parametrize("family", FAMILIES)
def test_serve_maps_the_robots_camera_names_and_lists_them_when_they_do_not_fit(family, checkpoints, tmp_path):
    from runtime.client import RemotePolicyError, WebsocketPolicy
    from runtime.observation import fake_observation
    from runtime.policy import load_bundle

    ckpt = checkpoints[family]
    bad = _rmuscle("serve", "--dense", "--model", str(ckpt), "--camera-map", "front=nope", "--port", "0")
    assert "checkpoint cameras ['nope'] the model lacks (it has ['cam_high', 'cam_wrist'])" in _refused(bad)
    proc, port = _serve("--dense", "--model", str(ckpt), "--camera-map", "front=cam_high", cwd=tmp_path)
    try:
        client = WebsocketPolicy(f"ws://127.0.0.1:{port}")
        assert client.metadata["camera_map"] == {"front": "cam_high"}
        assert "observation/images/front" in client.metadata["observation_spec"]
        wire = fake_observation(load_bundle(str(ckpt)).spec, np.random.default_rng(0)).to_wire()
        with pytest.raises(RemotePolicyError, match=r"it sent cameras \['cam_high', 'cam_wrist'\], the model expects "
                                                    r"\['front', 'cam_wrist'\].*--camera-map"):
            client.infer(wire)
        wire["observation/images/front"] = wire.pop("observation/images/cam_high")
        client = WebsocketPolicy(f"ws://127.0.0.1:{port}")
        reply = client.infer(wire)
        assert reply["actions"].shape[1] == 14 and np.isfinite(reply["actions"]).all()
        client.close()
    finally:
        err = _stop(proc)
    assert "robot camera front is the checkpoint's cam_high" in err


def _served_episodes(port: int, spec, episodes: int = 2, calls: int = 3) -> None:
    from runtime.client import WebsocketPolicy
    from runtime.observation import fake_observation

    client = WebsocketPolicy(f"ws://127.0.0.1:{port}")
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        client.reset()
        for _ in range(calls):
            obs = fake_observation(spec, rng)
            client.infer(obs.to_wire() | {"prompt": "move the bottle to the pad"})
        assert client.end_episode(True)["episode_end"]["recorded"] is True
    client.close()


@pytest.mark.parametrize("family", FAMILIES)
def test_a_recording_remembers_its_model_and_every_fingerprint_pair_agrees(family, checkpoints, tmp_path):
    """serve --record with --model X, then build-pack and validate with no --model: they run X and say so; the
    recording, the pack, validate and serve name one fingerprint. A failed check names its fix; a recorded
    model that is gone is named in the refusal."""
    from runtime.policy import load_bundle

    ckpt = tmp_path / "mine"
    shutil.copytree(checkpoints[family], ckpt)
    proc, port = _serve("--dense", "--model", str(ckpt), "--record", "served", cwd=tmp_path)
    try:
        _served_episodes(port, load_bundle(str(ckpt)).spec)
    finally:
        _stop(proc)
    meta = json.loads((tmp_path / "served" / "meta" / "rmuscle.json").read_text())
    assert meta["settings"]["model"] == str(ckpt.resolve())
    built, err = _json("build-pack", "served", "--out", "pack", "--preset", "default", cwd=tmp_path)
    assert built["model"] == str(ckpt.resolve()) and any("recorded" in c for c in built["choices"])
    assert f"model: {ckpt.resolve()} (recorded served" in err
    assert built["model_fingerprint"] == meta["settings"]["model_fingerprint"]  # serve --record → build-pack
    assert "Warning" not in err and "GenerationMixin" not in err  # other libraries' warnings: only under -v

    # build-pack → validate, with the model that built it; other libraries' warnings under -v only, once
    r = _rmuscle("-v", "validate", "pack", "--json", "--fidelity-calls", "2", cwd=tmp_path)
    report = json.loads(r.stdout)
    assert r.stderr.count("has generative capabilities") == (family == "xvla"), r.stderr[-3000:]
    assert report["model"] == str(ckpt.resolve()) and f"model: {ckpt.resolve()} (built pack" in r.stderr
    compat = next(c for c in report["checks"] if c["name"] == "compatibility")
    assert compat["ok"], compat

    proc, port = _serve("--pack", "pack", "--model", str(ckpt), "--calibrate", "off", cwd=tmp_path)  # build-pack → serve
    try:
        from runtime.client import WebsocketPolicy

        client = WebsocketPolicy(f"ws://127.0.0.1:{port}")
        assert client.metadata["model_fingerprint"] == built["model_fingerprint"]
        assert client.metadata["packs"][0]["in_service"] and client.metadata["packs"][0]["fallback_source"]
        client.close()
    finally:
        _stop(proc)

    thin = _rmuscle("validate", "pack", "--min-entries", "1000", "--fidelity-calls", "1", "--json", cwd=tmp_path)
    line = _failed_line(thin)
    failed = {c["name"]: c for c in json.loads(thin.stdout)["checks"] if not c["ok"]}
    assert "coverage.clusters" in failed and "coverage.regions" in failed, failed.keys()
    for name in ("coverage.clusters", "coverage.regions"):
        remedy = failed[name]["remedy"]
        assert "record more episodes" in remedy and "rmuscle build-pack served --out pack --overwrite" in remedy
        assert "--min-entries (now 1000)" in remedy and failed[name]["data"]["thin_episodes"]
    assert "coverage.clusters (" in line and "fix: record more episodes" in line and "rmuscle cluster served --fill" in line

    if family == "pi05":  # another --model goes on, and says so (the same code for both families)
        again, _ = _json("build-pack", "served", "--out", "pack2", "--preset", "default", "--model", "embedded",
                         cwd=tmp_path)
        assert any(f"was recorded by model {ckpt.resolve()}; running --model embedded instead" in c
                   for c in again["choices"])
    ckpt.rename(tmp_path / "moved")
    gone = _refused(_rmuscle("build-pack", "served", "--out", "pack3", cwd=tmp_path))
    assert f"was recorded by model {ckpt.resolve()}, which is not here; pass --model CHECKPOINT_DIR" in gone


HEAVY = re.compile(r"\|\s*(torch|transformers|lerobot)(\.|$)")


def test_bad_command_lines_are_refused_before_torch_transformers_or_lerobot_load(tmp_path):
    from builders.record import RecordSettings, record

    record(tmp_path / "ds", RecordSettings(task="bottle_to_pad", episodes_per_region=1, regions=1, n_action_steps=5))
    ds = str(tmp_path / "ds")
    lines = {
        "missing dataset": ["build-pack", str(tmp_path / "nope"), "--out", "x.zarr"],
        "unknown flag value": ["build-pack", ds, "--out", "x.zarr", "--arms", "7+x"],
        "missing episode": ["label", ds, "--episodes", "7", "--success"],
        "wrong model": ["profile", ds, "--model", str(tmp_path)],
        "missing model": ["serve", "--dense", "--model", str(tmp_path / "gone")],
        "bad camera name": ["build-pack", ds, "--out", "x.zarr", "--camera-map", "top=nonexistent"],
        "success episode absent": ["cluster", ds, "--success-episodes", "9"],
        "bad profile": ["build-pack", ds, "--out", "x.zarr", "--profile", str(tmp_path / "none.json")],
    }
    for what, args in lines.items():
        r = _rmuscle(*args, cwd=tmp_path, python_flags=("-X", "importtime"))
        said = [x for x in r.stderr.splitlines() if not x.startswith("import time:")]
        assert r.returncode == 2 and len(said) == 1 and said[0].startswith("rmuscle: error: "), (what, said)
        heavy = sorted({m.group(1) for x in r.stderr.splitlines() if (m := HEAVY.search(x))})
        assert not heavy, (what, heavy, said[0])


def test_choices_the_tool_makes_are_said(tmp_path):
    """A plain LeRobot dataset: the model, the arm layout and the call rate chosen are said on stderr and in --json;
    of two packs for one task, the one not served is named."""
    ds = lerobot_dataset(tmp_path / "plain", episodes=2, video=False)
    args = ["build-pack", str(ds), "--out", str(tmp_path / "packs" / "a.zarr"), "--camera-map", "top=cam_high",
            "--camera-map", "wrist=cam_wrist", "--preset", "default"]
    built, err = _json(*args)
    assert any(c.startswith("model: embedded (the default") for c in built["choices"])
    for said in ("arms: 6+1,6+1 (the default for a 14-D state; pass --arms", "policy calls every 10 frames"):
        assert any(n.startswith(said) for n in built["notes"]) and said in err, said
    shutil.copytree(tmp_path / "packs" / "a.zarr", tmp_path / "packs" / "b.zarr")
    proc, _ = _serve("--pack-dir", str(tmp_path / "packs"), "--verify", "none", cwd=tmp_path)
    err = " ".join(_stop(proc).split())
    assert "b.zarr not served" in err and "a.zarr serves its task" in err
    assert "dense below cosine" in err and "(the pack's calibration)" in err


SOURCES = ("runtime", "builders", "profiling", "rmuscle_cli")
API_FORM = re.compile(r"(?<![-\w])[a-z_]+=[A-Z][A-Z_]*\b|\b(runtime|builders)\.[a-z_]+\.[A-Za-z_]+\(")


def _raised_texts(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Raise) and node.exc is not None:
            for sub in ast.walk(node.exc):
                if isinstance(sub, ast.Constant) and isinstance(sub.value, str):
                    yield node.lineno, sub.value


def test_messages_name_the_flag_to_pass_not_an_api():
    """A refusal tells the user what to type: `--config NAME`, never `config=NAME` or a Python call."""
    found = []
    for pkg in SOURCES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            for line, text in _raised_texts(ast.parse(f.read_text())):
                if API_FORM.search(text):
                    found.append(f"{f.relative_to(ROOT)}:{line}: {text.strip()[:100]}")
    assert not found, "\n".join(found)
