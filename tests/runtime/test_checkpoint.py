"""Loader error cases, each with its message checked, and the known checkpoint traps."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from runtime.pi05.checkpoint import LANG, LM_HEAD, export_checkpoint, load_checkpoint
from runtime.errors import CheckpointError
from runtime.pi05.model import Pi05
from tests.conftest import make_inputs


@pytest.fixture
def ckpt(tmp_path):
    model = Pi05.from_config("tiny", seed=3)
    export_checkpoint(model, tmp_path / "ckpt")
    return model, tmp_path / "ckpt"


def _rewrite(path, fn):
    """The weights file edited by `fn`, its header's metadata (the export's format marker) kept."""
    from safetensors import safe_open

    with safe_open(str(path / "model.safetensors"), "pt") as f:
        metadata = f.metadata()
    tensors = load_file(str(path / "model.safetensors"))
    save_file(fn(tensors), str(path / "model.safetensors"), metadata=metadata)


def _actions(model, cfg):
    images, img_masks, tokens, masks, noise = make_inputs(cfg)
    return model.sample_actions(images, img_masks, tokens, masks, noise=noise)


def test_round_trip_is_exact(ckpt):
    model, path = ckpt
    loaded = load_checkpoint(path)  # sizes from rmuscle_config.json
    assert torch.equal(_actions(model, model.cfg), _actions(loaded, model.cfg))


def test_not_a_directory(tmp_path):
    with pytest.raises(CheckpointError, match="is not a directory"):
        load_checkpoint(tmp_path / "nope")


def test_missing_config(ckpt):
    _, path = ckpt
    (path / "config.json").unlink()
    with pytest.raises(CheckpointError, match=r"config.json is missing.*save_pretrained"):
        load_checkpoint(path)


def test_missing_weights(ckpt):
    _, path = ckpt
    (path / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"model.safetensors is missing"):
        load_checkpoint(path)


def test_truncated_weights(ckpt):
    _, path = ckpt
    f = path / "model.safetensors"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(CheckpointError, match=r"model.safetensors is truncated or corrupt"):
        load_checkpoint(path)


def test_corrupt_header(ckpt):
    _, path = ckpt
    f = path / "model.safetensors"
    data = bytearray(f.read_bytes())
    data[10] ^= 0xFF  # inside the JSON header
    f.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"truncated or corrupt"):
        load_checkpoint(path)


def test_other_policy_type(ckpt):
    _, path = ckpt
    conf = json.loads((path / "config.json").read_text())
    conf["type"] = "act"
    (path / "config.json").write_text(json.dumps(conf))
    with pytest.raises(CheckpointError, match=r"describes a 'act' policy, not 'pi05'"):
        load_checkpoint(path)


def test_missing_keys_are_listed(ckpt):
    _, path = ckpt
    _rewrite(path, lambda t: {k: v for k, v in t.items() if "time_mlp_in" not in k})
    with pytest.raises(CheckpointError, match=r"missing keys: time_mlp_in.weight, time_mlp_in.bias"):
        load_checkpoint(path)


def test_unexpected_keys_are_listed(ckpt):
    _, path = ckpt
    _rewrite(path, lambda t: {**t, "model.state_proj.weight": torch.zeros(2)})
    with pytest.raises(CheckpointError, match=r"unexpected keys: state_proj.weight"):
        load_checkpoint(path)


def test_wrong_shape_names_key_expected_and_got(ckpt):
    _, path = ckpt
    _rewrite(path, lambda t: {**t, "model.action_in_proj.weight": torch.zeros(32, 8)})
    with pytest.raises(CheckpointError, match=r"wrong shapes: action_in_proj.weight \(expected \(32, 16\), got \(32, 8\)\)"):
        load_checkpoint(path)


def test_config_override_is_checked_against_tensors(ckpt):
    _, path = ckpt
    with pytest.raises(CheckpointError, match=r"of config 'bench'\? pass --config NAME"):
        load_checkpoint(path, config="bench")


def test_traps_no_prefix_tied_embedding_and_mixed_dtypes(ckpt):
    model, path = ckpt

    def lerobot_like(t):
        out = {k.removeprefix("model."): v for k, v in t.items()}  # no `model.` prefix
        out.pop(LANG + "embed_tokens.weight")  # tied: only lm_head is present
        out[LM_HEAD] = out[LM_HEAD]
        for k in list(out)[:5]:
            out[k] = out[k].to(torch.bfloat16)  # mixed dtypes
        return out

    _rewrite(path, lerobot_like)
    loaded = load_checkpoint(path)
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    assert torch.allclose(_actions(model, model.cfg), _actions(loaded, model.cfg), atol=0.1)
    assert torch.equal(loaded.embed_tokens.weight, model.embed_tokens.weight)
