"""Shared fixtures: seeded tiny models and inputs built from the config (no downloads)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from runtime.config import from_name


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
