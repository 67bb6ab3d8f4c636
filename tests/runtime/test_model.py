"""The native model on its own: configs, shapes, determinism, FFN capture."""

from __future__ import annotations

import pytest
import torch

from runtime.pi05.config import CONFIGS
from runtime.pi05.config import Pi05Config, from_name
from runtime.errors import ConfigError
from runtime.pi05.model import GemmaFFN, Pi05, capture_ffn
from tests.conftest import make_inputs


def test_named_configs_hold_the_documented_sizes():
    tiny = from_name("tiny")
    assert (tiny.vision.width, tiny.vision.depth, tiny.vision.num_heads, tiny.vision.mlp_dim) == (32, 2, 2, 64)
    assert tiny.vision.tokens_per_image == 16
    assert (tiny.vlm.width, tiny.vlm.num_heads, tiny.vlm.num_kv_heads, tiny.vlm.head_dim, tiny.vlm.mlp_dim) == (64, 8, 1, 16, 128)
    assert (tiny.expert.width, tiny.expert.mlp_dim, tiny.vocab_size, tiny.chunk_size) == (32, 64, 1024, 10)
    wide = from_name("tiny_wide")  # tiny with a 4x wider expert FFN, and nothing else changed
    assert wide.expert.mlp_dim == 256 and wide.replace(name="tiny", expert=tiny.expert) == tiny
    pi05 = from_name("pi05")
    assert (pi05.vision.depth, pi05.vlm.depth, pi05.vlm.mlp_dim, pi05.expert.width, pi05.num_visual_tokens) == (27, 18, 16384, 1024, 768)
    bench = from_name("bench")
    assert (bench.vision.width, bench.vision.mlp_dim, bench.vlm.width, bench.vlm.mlp_dim, bench.expert.mlp_dim) == (1152, 4304, 2048, 16384, 4096)
    assert bench.vlm.depth == bench.vision.depth == 2 and bench.num_cameras == 3 and bench.tokenizer_max_length == 200


def test_config_errors_name_the_problem():
    with pytest.raises(ConfigError, match=r"unknown model config 'huge'; choose one of"):
        from_name("huge")
    with pytest.raises(ConfigError, match=r"feature_layer 9 outside 1..2"):
        from_name("tiny", feature_layer=9)
    tiny = from_name("tiny")
    with pytest.raises(ConfigError, match="must share head_dim"):
        tiny.replace(expert=tiny.expert.__class__(**{**tiny.expert.__dict__, "head_dim": 8}))
    with pytest.raises(ConfigError, match=r"chunk_size must be a positive int"):
        from_name("tiny", chunk_size=0)


def test_config_dict_round_trip_and_fingerprint():
    for cfg in CONFIGS.values():
        assert Pi05Config.from_dict(cfg.to_dict()) == cfg
    assert from_name("tiny").fingerprint() != from_name("tiny", chunk_size=5).fingerprint()


def test_from_config_is_deterministic(tiny_cfg):
    a, b = Pi05.from_config("tiny", seed=1), Pi05.from_config("tiny", seed=1)
    c = Pi05.from_config("tiny", seed=2)
    images, img_masks, tokens, masks, noise = make_inputs(tiny_cfg)
    out = [m.sample_actions(images, img_masks, tokens, masks, noise=noise) for m in (a, b, c)]
    assert torch.equal(out[0], out[1])
    assert not torch.allclose(out[0], out[2])


def test_actions_depend_on_the_observation(tiny_cfg):
    """A fresh model must not be blind to its prefix (a zero adaRMS gate would make it so)."""
    m = Pi05.from_config("tiny")
    images, img_masks, tokens, masks, noise = make_inputs(tiny_cfg)
    a = m.sample_actions(images, img_masks, tokens, masks, noise=noise)
    b = m.sample_actions([-i for i in images], img_masks, tokens, masks, noise=noise)
    assert (a - b).abs().max() > 1e-2


def test_capture_ffn_records_input_activation_output(tiny_cfg):
    m = Pi05.from_config("tiny")
    images, img_masks, tokens, masks, noise = make_inputs(tiny_cfg)
    with capture_ffn(m, "vlm") as vlm, capture_ffn(m, "expert") as expert:
        m.sample_actions(images, img_masks, tokens, masks, noise=noise)
    assert [r.layer for r in vlm] == [0] and all(r.step == -1 for r in vlm)  # the last VLM FFN is dead code
    assert len(expert) == tiny_cfg.num_steps * tiny_cfg.expert.depth
    assert [r.step for r in expert[::2]] == list(range(tiny_cfg.num_steps))
    r = vlm[0]
    S = tiny_cfg.num_visual_tokens + 27  # prompt columns padded in every sample are not computed
    assert r.x.shape == (2, S, 64) and r.h.shape == (2, S, 128)
    ffn = m.vlm_layers[0].ffn
    assert torch.allclose(ffn.down_proj(r.h), r.y) and torch.allclose(ffn.activation(r.x), r.h)
    assert all(layer.ffn.recorder is None for layer in m.vlm_layers)  # removed on exit


def test_ffn_is_a_swappable_module(tiny_cfg):
    m = Pi05.from_config("tiny")
    images, img_masks, tokens, masks, noise = make_inputs(tiny_cfg)
    base = m.sample_actions(images, img_masks, tokens, masks, noise=noise)

    class Zero(torch.nn.Module):
        def __init__(self, inner: GemmaFFN):
            super().__init__()
            self.inner = inner

        def forward(self, x):
            return torch.zeros_like(x)

    m.expert_layers[0].ffn = Zero(m.expert_layers[0].ffn)
    assert not torch.allclose(base, m.sample_actions(images, img_masks, tokens, masks, noise=noise))


def test_trim_padding_keeps_every_column_some_sample_uses():
    from runtime.pi05.model import trim_padding

    tokens = torch.arange(12).view(2, 6)
    masks = torch.tensor([[1, 1, 0, 0, 0, 0], [1, 0, 1, 0, 0, 0]], dtype=torch.bool)
    t, m = trim_padding(tokens, masks)
    assert t.tolist() == [[0, 1, 2], [6, 7, 8]] and m.shape == (2, 3)
    t, m = trim_padding(tokens, torch.zeros(2, 6, dtype=torch.bool))
    assert t.shape == (2, 1)
