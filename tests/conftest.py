"""Shared fixtures: seeded tiny models and inputs built from the config (no downloads)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from runtime.pi05.config import from_name

# `--dtype auto` must not depend on the CPU the suite runs on (AMX machines would pick bf16): tests
# that mean bf16 ask for it, and tests/runtime/test_precision.py exercises the detection itself.
os.environ.setdefault("RMUSCLE_NATIVE_BF16", "0")
# The Meta-World workstation renders offscreen (Mesa's EGL); MuJoCo reads this when it is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
CLIENT_VENV = ROOT / ".venv-client"


@pytest.fixture(autouse=True)
def _deterministic():
    torch.manual_seed(0)
    torch.set_num_threads(2)
    yield


@pytest.fixture
def tiny_cfg():
    return from_name("tiny")


def make_inputs(cfg, batch: int = 2, seed: int = 1, masked_camera: bool = True):
    """Random model inputs: images in [-1, 1], one camera masked out for sample 1, uneven padding."""
    g = torch.Generator().manual_seed(seed)
    s = cfg.vision.image_size
    images = [torch.rand(batch, 3, s, s, generator=g) * 2 - 1 for _ in range(cfg.num_cameras)]
    img_masks = [torch.ones(batch, dtype=torch.bool) for _ in images]
    if masked_camera and batch > 1:
        img_masks[-1][1] = False
    L = cfg.tokenizer_max_length
    tokens = torch.randint(0, cfg.vocab_size, (batch, L), generator=g)
    masks = torch.zeros(batch, L, dtype=torch.bool)
    for b in range(batch):
        masks[b, : L // 2 + 3 * b] = True
    noise = torch.randn(batch, cfg.chunk_size, cfg.max_action_dim, generator=g)
    return images, img_masks, tokens, masks, noise


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def s3_server():
    """A real S3 API (moto's server) on loopback, with a bucket; yields fsspec storage options."""
    import os
    import socket

    from moto.server import ThreadedMotoServer

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    for k, v in {"AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1"}.items():
        os.environ.setdefault(k, v)
    endpoint = f"http://127.0.0.1:{port}"
    import boto3

    boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1").create_bucket(Bucket="packs")
    os.environ["RMUSCLE_S3_ENDPOINT"] = endpoint
    yield {"client_kwargs": {"endpoint_url": endpoint}}
    os.environ.pop("RMUSCLE_S3_ENDPOINT", None)
    server.stop()


def expert_pack(root, episodes_per_region: int, task: str = "bottle_to_pad"):
    """Record expert episodes in every region and build a pack of them with the embedded model."""
    from builders.build_pack import build_pack
    from builders.record import RecordSettings, record
    from runtime.pack import open_pack

    record(root / "eps", RecordSettings(task=task, episodes_per_region=episodes_per_region, regions=4, n_action_steps=5))
    build_pack(root / "eps", str(root / "pack.zarr"))
    return open_pack(root / "pack.zarr")


def lerobot_dataset(root, task: str = "bottle_to_pad", episodes: int = 4, cameras=("top", "wrist"),
                    size: tuple[int, int] = (48, 64), video: bool = True, success_column: bool = False, seed: int = 0):
    """A dataset written with LeRobot's own API as lerobot-record would: the workstation's expert at a
    camera-native size (48x64), cameras under the robot's names, video features; no rMuscle columns."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from builders.rollout import ExpertActor, run_episode
    from builders.workstation import StationConfig, task as family

    h, w = size
    station = StationConfig(task=task, image_size=w, cameras=("cam_high", "cam_wrist"))
    feats = {f"observation.images.{c}": {"dtype": "video" if video else "image", "shape": (h, w, 3),
                                         "names": ["height", "width", "channels"]} for c in cameras}
    feats["observation.state"] = {"dtype": "float32", "shape": (14,), "names": None}
    feats["action"] = {"dtype": "float32", "shape": (14,), "names": None}
    if success_column:
        feats["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    ds = LeRobotDataset.create("user/robot", fps=10, features=feats, root=root, use_videos=video)
    outcomes = []
    for e in range(episodes):
        ep = run_episode(station, ExpertActor(), seed + e, e % 4, 10)
        for t, fr in enumerate(ep.frames):
            frame = {f"observation.images.{c}": fr.images[src][(w - h) // 2:(w - h) // 2 + h]
                     for c, src in zip(cameras, station.cameras)}
            frame.update({"observation.state": fr.state, "action": fr.action, "task": family(task).instruction})
            if success_column:  # as sim datasets mark it: true from the frame the task is done
                frame["next.success"] = np.array([bool(ep.success and e % 2 == 0 and t == len(ep.frames) - 1)])
            ds.add_frame(frame)
        ds.save_episode()
        outcomes.append(ep.success)
    ds.finalize()
    return root


@pytest.fixture(scope="session")
def client_python() -> Path:
    """The robot side's environment: openpi-client 0.1.2 (numpy < 2), made once if missing."""
    py = CLIENT_VENV / "bin" / "python"
    if not py.exists():
        subprocess.run([sys.executable, "-m", "venv", str(CLIENT_VENV)], check=True)
        # openpi-client 0.1.2 imports typing_extensions without declaring it
        subprocess.run([str(py), "-m", "pip", "install", "-q", "openpi-client==0.1.2", "typing_extensions"], check=True)
    return py


def groot_checkpoint(root, seed: int = 0, config: str = "tiny"):
    """A tiny random GR00T N1.6 for the synthetic workstation (its two cameras, 14-D state and action) in
    Isaac-GR00T's layout, with the shipped Eagle-layout tokenizer: `rmuscle new-checkpoint --family groot`."""
    from builders.new_checkpoint import new_checkpoint

    new_checkpoint(root, family="groot", config=config, cameras=("cam_high", "cam_wrist"), state_dim=14, seed=seed,
                   overwrite=True)
    return root


def xvla_checkpoint(root, seed: int = 0, domain_id: int | None = None):
    """A tiny random X-VLA for the synthetic workstation (its two cameras, 14-D state and action), saved in
    LeRobot's XVLAPolicy layout with a small BART-layout tokenizer of the workstation's instructions."""
    import json

    from builders.workstation import TASKS
    from builders.xvla_tokenizer import write_bart_tokenizer
    from runtime.xvla.model import XVLA
    from runtime.xvla.checkpoint import export_xvla_checkpoint
    from runtime.xvla.config import xvla_config

    cfg = xvla_config("xvla_tiny").replace(action_dim=14, max_state_dim=16)
    export_xvla_checkpoint(XVLA.from_config(cfg, seed=seed), root, state_dim=14, cameras=("cam_high", "cam_wrist"))
    write_bart_tokenizer(root, [t.instruction for t in TASKS.values()])
    if domain_id is not None:
        (root / "policy_preprocessor.json").write_text(json.dumps({"steps": [
            {"registry_name": "xvla_add_domain_id", "config": {"domain_id": domain_id}}]}))
    return root
