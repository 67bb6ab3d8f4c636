"""Precision as an option: `auto`'s detection, the cast (which weights stay fp32), fingerprints that
survive it, and the caches in bf16."""

from __future__ import annotations

import pytest
import torch

from runtime import precision
from runtime.pi05.caches import CachedPi05
from runtime.errors import BadInputError
from runtime.pi05.model import Pi05
from runtime.ratios import Ratios
from tests.runtime.test_caches import _batch1, _entry


@pytest.mark.parametrize("flags, env, want", [
    ({"avx2", "amx_bf16", "amx_tile"}, None, "bfloat16"),
    ({"avx512f", "avx512_bf16"}, None, "bfloat16"),
    ({"avx2", "avx512f"}, None, "float32"),  # AVX512 without its BF16 extension: emulated, slower
    ({"avx2", "amx_bf16"}, "0", "float32"),  # the override wins over the flags
    ({"avx2"}, "1", "bfloat16"),
])
def test_auto_follows_the_cpus_own_flags_unless_overridden(monkeypatch, flags, env, want):
    monkeypatch.setattr(precision, "_cpu_flags", lambda: set(flags))
    if env is None:
        monkeypatch.delenv(precision.NATIVE_ENV, raising=False)
    else:
        monkeypatch.setenv(precision.NATIVE_ENV, env)
    p = precision.resolve("auto")
    assert p.dtype == want and p.requested == "auto" and p.reason.startswith("auto")


def test_explicit_choices_and_refusals(monkeypatch):
    monkeypatch.setenv(precision.NATIVE_ENV, "0")
    assert precision.resolve("float32").dtype == "float32"
    slow = precision.resolve("bfloat16")
    assert slow.dtype == "bfloat16" and "emulates" in slow.reason  # honoured, and the line says it is slow here
    with pytest.raises(BadInputError, match="choose one of auto, float32, bfloat16"):
        precision.resolve("float16")
    monkeypatch.setenv(precision.NATIVE_ENV, "yes")
    with pytest.raises(BadInputError, match="RMUSCLE_NATIVE_BF16"):
        precision.resolve("auto")


def test_the_cast_keeps_norms_and_small_projections_in_fp32_and_the_fingerprint():
    from runtime.policy import embedded_bundle, load_bundle

    b32 = embedded_bundle()
    fp = b32.fingerprint()
    b16 = load_bundle("embedded", dtype="bfloat16")
    assert b16.cfg.dtype == "bfloat16" and b16.precision.dtype == "bfloat16"
    assert b16.fingerprint() == fp  # the checkpoint's identity, whatever it runs in
    dtypes = {n: p.dtype for n, p in b16.model.named_parameters()}
    assert dtypes["vlm_layers.0.ffn.gate_proj.weight"] == torch.bfloat16
    assert dtypes["expert_layers.1.attn.q_proj.weight"] == torch.bfloat16
    assert dtypes["vision.layers.0.mlp.fc1.weight"] == torch.bfloat16
    for kept in ("vlm_layers.0.ffn_norm.weight", "vlm_norm.weight", "expert_layers.0.attn_norm.dense.weight",
                 "expert_norm.dense.bias", "action_in_proj.weight", "action_out_proj.bias", "time_mlp_in.weight",
                 "vision.patch_embed.weight", "vision.pos_embed"):
        assert dtypes[kept] == torch.float32, kept
    assert load_bundle("embedded", dtype="float32").cfg.dtype == "float32"


def test_bf16_dense_actions_stay_near_fp32():
    m32 = Pi05.from_config("tiny", seed=0)
    m16 = Pi05.from_config("tiny", seed=0).to_precision("bfloat16")
    inputs, noise = _batch1(m32.cfg)
    a32 = m32.sample_actions(*inputs, noise=noise)
    a16 = m16.sample_actions(*inputs, noise=noise)
    assert a16.dtype == torch.float32
    gap = (a16 - a32).abs().max().item()
    assert 0 < gap < 0.05 * a32.abs().max().item()  # bf16 ran, and stayed close


def test_bf16_caches_at_ratio_one_stay_at_dense_bf16():
    """In bf16 the Action Cache's regrouped sum is not bit-exact: at ratio 1 it must stay much nearer
    dense bf16 than dense bf16 is to fp32."""
    m32 = Pi05.from_config("tiny", seed=0)
    m16 = Pi05.from_config("tiny", seed=0).to_precision("bfloat16")
    inputs, noise = _batch1(m16.cfg)
    entry = _entry(m16, inputs, noise)
    assert entry.x_ref[0].dtype == torch.bfloat16  # reference rows kept in the model's precision
    dense16 = m16.sample_actions(*inputs, noise=noise)
    spread = (dense16 - m32.sample_actions(*inputs, noise=noise)).abs().max().item()
    cached = CachedPi05(m16)
    actions, stats = cached.run(inputs, entry, Ratios(1.0, 1.0), noise)
    gathered = next(iter(entry._gathered.values()))
    assert gathered.gate.dtype == torch.bfloat16  # masked weights gathered and kept in bf16
    assert (actions - dense16).abs().max().item() <= 0.5 * spread
    partial, _ = cached.run(inputs, entry, Ratios(0.5, 0.5), noise)
    assert torch.isfinite(partial).all()


def test_the_metadata_frame_says_which_precision_serves_and_why():
    from runtime.deploy import DeployConfig
    from runtime.policy import load_bundle
    from runtime.server import ServerConfig, build_server

    meta = build_server(load_bundle("embedded", dtype="auto"), [], DeployConfig(dense=True), ServerConfig(port=0)).metadata()
    assert meta["dtype"] == "float32" and "no native bf16" in meta["dtype_reason"]  # the suite pins auto's detection off
    meta = build_server(load_bundle("embedded", dtype="bfloat16"), [], DeployConfig(dense=True), ServerConfig(port=0)).metadata()
    assert meta["dtype"] == "bfloat16" and meta["dtype_reason"].startswith("asked for")
