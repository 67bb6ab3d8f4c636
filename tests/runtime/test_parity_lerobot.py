"""Parity with LeRobot 0.4.4's PI05Pytorch at tiny sizes, through our production loader.

Stages are compared one by one (vision features, prefix hidden states and KV, one velocity,
the whole sampler) so a failure names where the models part.
"""

from __future__ import annotations

import math

import pytest
import torch

from profiling.lerobot_ref import build_policy, load_policy
from runtime.pi05.checkpoint import export_checkpoint, load_checkpoint
from runtime.pi05.model import Pi05
from tests.conftest import make_inputs

TOL = 1e-4


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    from runtime.pi05.config import from_name

    cfg = from_name("tiny")
    policy = build_policy(cfg, seed=0)  # every parameter randomised, norms and adaRMS included
    d = tmp_path_factory.mktemp("lerobot_ckpt")
    policy.save_pretrained(d)  # LeRobot's own save code
    return cfg, policy, load_checkpoint(d, config="tiny")


def _max_diff(a, b):
    return (a - b).abs().max().item()


def test_vision_features_match(pair):
    cfg, policy, ours = pair
    images, *_ = make_inputs(cfg)
    with torch.no_grad():
        theirs = policy.model.paligemma_with_expert.embed_image(images[0])
        mine = ours.projector(ours.vision(images[0])[0])
    assert theirs.shape == mine.shape == (2, cfg.vision.tokens_per_image, cfg.vlm.width)
    assert _max_diff(theirs, mine) < TOL


def test_prefix_hidden_states_and_kv_match(pair):
    cfg, policy, ours = pair
    images, img_masks, tokens, masks, _ = make_inputs(cfg)
    m = policy.model
    from lerobot.policies.pi05.modeling_pi05 import make_att_2d_masks

    with torch.no_grad():
        embs, pad, att = m.embed_prefix(images, img_masks, tokens, masks)
        mask4d = m._prepare_attention_masks_4d(make_att_2d_masks(pad, att))
        out = m.paligemma_with_expert.paligemma.language_model.forward(
            inputs_embeds=embs, attention_mask=mask4d, position_ids=torch.cumsum(pad, 1) - 1,
            use_cache=True, output_hidden_states=True)
        prefix = ours.prefill(images, img_masks, tokens, masks, keep_hidden=True)
    n = cfg.vlm.depth
    S = prefix.pad_mask.shape[1]  # ours drops prompt columns padded in every sample
    valid = prefix.pad_mask  # compare the rows any output can depend on
    assert S < pad.shape[1] and torch.equal(pad[:, :S], valid) and not pad[:, S:].any()
    theirs_h = out.hidden_states  # input, after layers 0..n-2, final norm
    for i in range(n):
        assert _max_diff(theirs_h[i][:, :S][valid], prefix.hidden[i][valid]) < TOL, f"hidden state before VLM layer {i}"
    assert _max_diff(theirs_h[-1][:, :S][valid], prefix.hidden[-1][valid]) < TOL, "final VLM norm"
    for i in range(n):
        k, v = out.past_key_values[i]
        kv_valid = valid[:, None, :]  # [B, 1, S] over the KV head axis
        assert _max_diff(k[:, :, :S][kv_valid], prefix.keys[i][kv_valid]) < TOL, f"keys of layer {i}"
        assert _max_diff(v[:, :, :S][kv_valid], prefix.values[i][kv_valid]) < TOL, f"values of layer {i}"


def test_one_velocity_matches(pair):
    cfg, policy, ours = pair
    images, img_masks, tokens, masks, noise = make_inputs(cfg)
    m = policy.model
    with torch.no_grad():
        # LeRobot: one denoise step at t = 1 on the prefix KV.
        embs, pad, att = m.embed_prefix(images, img_masks, tokens, masks)
        from lerobot.policies.pi05.modeling_pi05 import make_att_2d_masks

        mask4d = m._prepare_attention_masks_4d(make_att_2d_masks(pad, att))
        _, kv = m.paligemma_with_expert.forward(attention_mask=mask4d, position_ids=torch.cumsum(pad, 1) - 1,
                                                past_key_values=None, inputs_embeds=[embs, None], use_cache=True)
        v_theirs = m.denoise_step(pad, kv, noise, torch.ones(2))
        # Ours: the sampler with one step takes exactly x ← x − v, so v = noise − x.
        x1 = ours.denoise(ours.prefill(images, img_masks, tokens, masks), noise, num_steps=1)
    assert _max_diff(v_theirs, noise - x1) < TOL


def test_sample_actions_match(pair):
    cfg, policy, ours = pair
    images, img_masks, tokens, masks, noise = make_inputs(cfg)
    with torch.no_grad():
        theirs = policy.model.sample_actions(images, img_masks, tokens, masks, noise=noise.clone())
    mine = ours.sample_actions(images, img_masks, tokens, masks, noise=noise.clone())
    assert mine.shape == theirs.shape == (2, cfg.chunk_size, cfg.max_action_dim)
    assert theirs.abs().max() > 0.1  # not a degenerate model
    assert _max_diff(theirs, mine) < TOL


def test_num_steps_argument_matches(pair):
    cfg, policy, ours = pair
    images, img_masks, tokens, masks, noise = make_inputs(cfg)
    with torch.no_grad():
        theirs = policy.model.sample_actions(images, img_masks, tokens, masks, noise=noise.clone(), num_steps=4)
    mine = ours.sample_actions(images, img_masks, tokens, masks, noise=noise.clone(), num_steps=4)
    assert _max_diff(theirs, mine) < TOL


def test_our_export_loads_in_lerobot_with_same_actions(tmp_path, tiny_cfg, capsys):
    ours = Pi05.from_config("tiny", seed=7)
    export_checkpoint(ours, tmp_path)
    policy = load_policy(tmp_path, tiny_cfg)
    printed = capsys.readouterr().out
    assert "All keys loaded successfully" in printed, printed  # LeRobot swallows load errors: check its words
    images, img_masks, tokens, masks, noise = make_inputs(tiny_cfg)
    with torch.no_grad():
        theirs = policy.model.sample_actions(images, img_masks, tokens, masks, noise=noise.clone())
    mine = ours.sample_actions(images, img_masks, tokens, masks, noise=noise.clone())
    assert _max_diff(theirs, mine) < TOL
    assert math.isfinite(theirs.abs().max().item())


def test_training_loss_matches_lerobot_forward(pair):
    cfg, policy, ours = pair
    images, img_masks, tokens, masks, noise = make_inputs(cfg)
    g = torch.Generator().manual_seed(5)
    actions = torch.randn(noise.shape, generator=g)
    time = torch.tensor([0.3, 0.9])
    with torch.no_grad():
        theirs = policy.model.forward(images, img_masks, tokens, masks, actions, noise=noise, time=time)
        mine = ours.flow_loss(images, img_masks, tokens, masks, actions, noise, time)
    assert theirs.shape == mine.shape
    assert _max_diff(theirs, mine) < TOL


# bf16: our model against LeRobot's own bf16 π0.5 (config.json "dtype": "bfloat16", so LeRobot casts it
# itself). bf16 rounds differently at every cast point, so exact agreement is not expected; the
# tolerance is relative to LeRobot's own fp32-vs-bf16 spread: ours must sit well inside it.
BF16_SPREAD_FRACTION = 0.5


@pytest.fixture(scope="module")
def bf16_trio(pair, tmp_path_factory):
    import json
    import shutil

    cfg, policy32, _ = pair
    src = tmp_path_factory.mktemp("lerobot_ckpt_bf16")
    policy32.save_pretrained(src)
    conf = json.loads((src / "config.json").read_text())
    conf["dtype"] = "bfloat16"
    (src / "config.json").write_text(json.dumps(conf))
    policy16 = load_policy(src, cfg)
    assert policy16.model.paligemma_with_expert.paligemma.model.language_model.layers[0].mlp.up_proj.weight.dtype == torch.bfloat16
    ours16 = load_checkpoint(src, config="tiny").to_precision("bfloat16")
    shutil.rmtree(src)
    return cfg, policy32, policy16, ours16


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_bf16_actions_sit_inside_lerobots_own_bf16_spread(bf16_trio, seed):
    cfg, policy32, policy16, ours16 = bf16_trio
    assert ours16.expert_layers[0].ffn.up_proj.weight.dtype == torch.bfloat16
    assert ours16.expert_layers[0].ffn_norm.dense.weight.dtype == torch.float32  # kept fp32, as LeRobot keeps it
    images, img_masks, tokens, masks, noise = make_inputs(cfg, seed=seed)
    with torch.no_grad():
        theirs32 = policy32.model.sample_actions(images, img_masks, tokens, masks, noise=noise.clone())
        theirs16 = policy16.model.sample_actions(images, img_masks, tokens, masks, noise=noise.clone())
    mine16 = ours16.sample_actions(images, img_masks, tokens, masks, noise=noise.clone())
    spread = _max_diff(theirs32, theirs16)
    assert spread > 1e-4  # bf16 really ran on both sides
    assert mine16.dtype == torch.float32  # the flow update stays fp32
    assert _max_diff(mine16, theirs16) <= BF16_SPREAD_FRACTION * spread, (_max_diff(mine16, theirs16), spread)


def test_bf16_vision_features_sit_inside_lerobots_own_bf16_spread(bf16_trio):
    cfg, policy32, policy16, ours16 = bf16_trio
    images, *_ = make_inputs(cfg)
    with torch.no_grad():
        t32 = policy32.model.paligemma_with_expert.embed_image(images[0])
        t16 = policy16.model.paligemma_with_expert.embed_image(images[0].to(torch.bfloat16))
        m16 = ours16.projector(ours16.vision(images[0])[0])
    spread = _max_diff(t32, t16.float())
    assert spread > 1e-4
    # Both are bf16 tensors here: one ulp at their scale (~1e-3) already parts them, so the bound is
    # the whole spread: ours is no further from LeRobot's bf16 than LeRobot's own fp32 is.
    assert _max_diff(m16.float(), t16.float()) <= spread
