"""A user's own LeRobot material end to end: a dataset written with LeRobot's API (video cameras at a
native size, other camera names, no rMuscle columns) and a checkpoint LeRobot saved (tiny sizes,
its own normaliser files, a SentencePiece tokenizer beside it) through profile → build-pack →
validate → serve, answering LeRobot-style observations."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from rmuscle_cli.main import app
from tests.conftest import lerobot_dataset

runner = CliRunner()


def _sentencepiece(path, vocab_size: int = 250):
    """A real SentencePiece model over the prompts this robot's policy sees (PaliGemma's cannot be downloaded)."""
    import sentencepiece

    from runtime.pi05.preprocess import build_prompt

    rng = np.random.default_rng(0)
    corpus = path.with_suffix(".txt")
    corpus.write_text("\n".join(build_prompt("move the bottle to the pad", rng.integers(0, 256, 16)) for _ in range(500)))
    sentencepiece.SentencePieceTrainer.train(input=str(corpus), model_prefix=str(path.with_suffix("")),
                                             vocab_size=vocab_size, model_type="unigram", bos_id=1, eos_id=2, pad_id=0,
                                             unk_id=3, minloglevel=2)
    return path.with_suffix(".model")


@pytest.fixture(scope="module")
def user(tmp_path_factory):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from profiling.lerobot_ref import build_policy
    from runtime.checkpoint import write_processors
    from runtime.pi05.config import from_name

    d = tmp_path_factory.mktemp("user")
    ds = lerobot_dataset(d / "dataset", episodes=6, cameras=("top", "wrist"), size=(48, 64), video=True)
    policy = build_policy(from_name("tiny"), seed=0, action_dim=14, state_dim=14)
    policy.save_pretrained(d / "ckpt")  # LeRobot's own save: config.json + model.safetensors, no tokenizer
    stats = LeRobotDataset("user/robot", root=ds).meta.stats
    write_processors(d / "ckpt", {k: {s: np.asarray(v, np.float32) for s, v in stats[k].items()}
                                   for k in ("observation.state", "action")}, 14, 14)
    return ds, d / "ckpt", _sentencepiece(d / "tok.model"), d


MODEL = ["--config", "tiny", "--camera-map", "top=cam0", "--camera-map", "wrist=cam1"]


def test_a_lerobot_dataset_and_checkpoint_go_through_profile_build_validate_serve(user):
    ds, ckpt, tok, d = user
    r = runner.invoke(app, ["profile", str(ds), "--model", str(ckpt), *MODEL, "--out", str(d / "profile.json")])
    assert r.exit_code == 2 and "holds no tokenizer" in r.stderr  # LeRobot saves none: refused, never hashed
    model = ["--model", str(ckpt), "--tokenizer", str(tok), *MODEL]
    r = runner.invoke(app, ["profile", str(ds), *model, "--out", str(d / "profile.json"), "--max-calls", "40"])
    assert r.exit_code == 0, r.output
    assert "references: all 6 episodes" in " ".join(r.output.split())
    r = runner.invoke(app, ["build-pack", str(ds), *model, "--profile", str(d / "profile.json"), "--out",
                            str(d / "pack.zarr"), "--json"])
    assert r.exit_code == 0, r.output
    built = json.loads(r.stdout)
    assert built["episodes"] == 6 and built["arm_layout"] == "6+1,6+1"
    r = runner.invoke(app, ["validate", str(d / "pack.zarr"), "--model", str(ckpt), "--tokenizer", str(tok),
                            "--config", "tiny", "--min-entries", "1", "--json"])
    assert r.exit_code == 0, r.output
    from builders.serving import ServeOptions, assemble
    from runtime import codec
    from runtime.server import BackgroundServer, ServerConfig

    serving = assemble(ServeOptions(model=str(ckpt), config="tiny", tokenizer=tok, packs=[str(d / "pack.zarr")]),
                       ServerConfig(port=0))
    with BackgroundServer(serving.server) as bg:
        from websockets.sync.client import connect

        with connect(bg.url, compression=None, max_size=None) as ws:
            meta = codec.unpackb(ws.recv())
            assert meta["packs"][0]["ratios"] == {"rho_p": built["rho_p"], "rho_n": built["rho_n"]}
            rng = np.random.default_rng(0)
            obs = {"observation.images.cam0": rng.integers(0, 256, (3, 48, 64), dtype=np.uint8),  # CHW, native size
                   "observation.images.cam1": rng.integers(0, 256, (48, 64, 3), dtype=np.uint8),
                   "observation.state": rng.normal(size=14).astype(np.float32), "task": "move the bottle to the pad"}
            ws.send(codec.packb(obs))
            reply = codec.unpackb(ws.recv())
    serving.close()
    assert reply["actions"].shape == (10, 14) and reply["rmuscle"]["pack"] == f"{built['task']}@v1"
