"""A GR00T N1.6 checkpoint directory in Isaac-GR00T's layout (runtime/groot/checkpoint.py): its config.json and
sharded weights make the config and the model, and what does not fit is refused in one line."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from runtime.errors import CheckpointError
from runtime.groot.checkpoint import config_from_checkpoint, eagle_config, isaac_config, isaac_keys, load_checkpoint
from runtime.groot.config import groot_config
from runtime.groot.model import GrootN16


def save_isaac(model: GrootN16, where, shards: int = 2) -> None:
    """As Isaac-GR00T's save_pretrained lays a model out: config.json, weights in shards with their index."""
    where.mkdir(parents=True, exist_ok=True)
    (where / "config.json").write_text(json.dumps(isaac_config(model.cfg)))
    theirs = {k: v.contiguous() for k, v in isaac_keys(model).items()}
    theirs["backbone.model.language_model.lm_head.weight"] = torch.zeros(model.cfg.vocab_size, 4)  # never run
    keys = sorted(theirs)
    weight_map = {}
    for i in range(shards):
        name = f"model-{i + 1:05d}-of-{shards:05d}.safetensors"
        part = {k: theirs[k] for k in keys[i::shards]}
        save_file(part, str(where / name))
        weight_map.update({k: name for k in part})
    (where / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))


def eagle_dir(cfg, where):
    where.mkdir(parents=True, exist_ok=True)
    (where / "config.json").write_text(json.dumps(eagle_config(cfg)))
    return where


def test_a_sharded_isaac_checkpoint_loads_to_the_same_model(tmp_path):
    cfg = groot_config("groot_tiny").replace(rope_theta=5000.0)  # a constant only Eagle's config.json carries
    model = GrootN16.from_config(cfg, seed=3, image_token_index=7)
    save_isaac(model, tmp_path / "ckpt")
    got = config_from_checkpoint(tmp_path / "ckpt", eagle_dir(cfg, tmp_path / "eagle"))
    assert got.replace(name=cfg.name) == cfg
    loaded = load_checkpoint(tmp_path / "ckpt", image_token_index=7, eagle=tmp_path / "eagle")
    ours, theirs = model.state_dict(), loaded.state_dict()
    assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)
    g = torch.Generator().manual_seed(0)
    ids = torch.randint(0, 7, (1, 6), generator=g)
    ids[0, 1:5] = 7  # one 16² image at patch 4: 4 × 4 patches → 2 × 2 tokens
    args = (ids, torch.ones(1, 6, dtype=torch.bool), torch.randn(1, 3, 16, 16, generator=g),
            torch.randn(1, 1, cfg.max_state_dim, generator=g), torch.tensor([1]),
            torch.randn(1, cfg.action_horizon, cfg.max_action_dim, generator=g))
    assert torch.equal(model.get_action(*args), loaded.get_action(*args))


def test_what_does_not_fit_is_refused_in_one_line(tmp_path):
    cfg = groot_config("groot_tiny")
    model = GrootN16.from_config(cfg, image_token_index=7)
    save_isaac(model, tmp_path / "ckpt")
    eagle = eagle_dir(cfg, tmp_path / "eagle")
    with pytest.raises(CheckpointError, match="is not nvidia/Eagle-Block2A-2B-v2 at its released widths .*--tokenizer DIR"):
        config_from_checkpoint(tmp_path / "ckpt")  # tiny widths: the heads cannot be told without Eagle's config
    conf = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    for change, message in (({"select_layer": 1}, "selects LLM layer 1; the weights hold 2 layers"),
                            ({"use_alternate_vl_dit": False}, "a plain DiT head"),
                            ({"model_type": "Gr00tN1d5"}, "'Gr00tN1d5' model, not GR00T N1.6"),
                            ({"backbone_embedding_dim": 32}, "backbone_embedding_dim 32 differs from the weights' LLM width 40")):
        (tmp_path / "ckpt" / "config.json").write_text(json.dumps({**conf, **change}))
        with pytest.raises(CheckpointError, match=message):
            config_from_checkpoint(tmp_path / "ckpt", eagle)
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(conf))
    # a weight of another size: named, with the config's
    shard = tmp_path / "ckpt" / "model-00001-of-00002.safetensors"
    from safetensors.torch import load_file

    part = load_file(str(shard))
    key = next(k for k in part if k.startswith("action_head.model.proj_out_2"))
    part[key] = torch.zeros(3, 3)
    save_file(part, str(shard))
    with pytest.raises(CheckpointError, match="proj_out_2"):
        load_checkpoint(tmp_path / "ckpt", 7, eagle)
    (tmp_path / "ckpt" / "model-00002-of-00002.safetensors").write_bytes(b"not safetensors")  # a traceback before
    with pytest.raises(CheckpointError, match="model-00002-of-00002.safetensors is truncated or corrupt"):
        config_from_checkpoint(tmp_path / "ckpt", eagle)
    (tmp_path / "ckpt" / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="config.json is not valid JSON"):
        config_from_checkpoint(tmp_path / "ckpt", eagle)
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(conf))
    (tmp_path / "ckpt" / "model-00002-of-00002.safetensors").unlink()
    with pytest.raises(CheckpointError, match="missing shards: model-00002-of-00002.safetensors"):
        load_checkpoint(tmp_path / "ckpt", 7, eagle)
