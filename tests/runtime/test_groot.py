"""GR00T N1.6's action head, piece by piece against LeRobot 0.4.4's GR00T action-head modules (N1.5's, the same
diffusers blocks, AdaLN, time encoders and per-embodiment projections) with the same weights, and whole against a
re-statement of Isaac-GR00T's `AlternateVLDiT` loop over those modules; the hoisted cross-attention keys and
values against recomputing them at every step."""

from __future__ import annotations

import pytest
import torch

from runtime.errors import ConfigError
from runtime.groot.config import GrootConfig, groot_config
from runtime.groot.model import GrootActionHead

TOL = 1e-5


@pytest.fixture(scope="module")
def head():
    return GrootActionHead.from_config("groot_tiny", seed=0)


def _randomise(module, seed: int):
    """Every parameter random (LeRobot's zero-initialised biases would hide a swapped bias)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(0.2 * torch.randn(p.shape, generator=g))
    return module


def _lerobot_dit(cfg: GrootConfig):
    from lerobot.policies.groot.action_head.cross_attention_dit import DiT

    return DiT(num_attention_heads=cfg.num_heads, attention_head_dim=cfg.head_dim, output_dim=cfg.hidden_size,
               num_layers=cfg.num_layers, positional_embeddings=None, norm_type="ada_norm", final_dropout=True,
               interleave_self_attention=True, cross_attention_dim=cfg.backbone_embedding_dim).eval()


def _inputs(cfg: GrootConfig, B: int = 2, S: int = 11, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    vl = torch.randn(B, S, cfg.backbone_embedding_dim, generator=g)
    image_mask = torch.zeros(B, S, dtype=torch.bool)
    image_mask[:, 2:7] = True  # image tokens inside the prompt, as Eagle lays them out
    attention_mask = torch.ones(B, S, dtype=torch.bool)
    attention_mask[1, -2:] = False  # the second sample is padded
    state = torch.randn(B, 1, cfg.max_state_dim, generator=g)
    noise = torch.randn(B, cfg.action_horizon, cfg.max_action_dim, generator=g)
    return vl, image_mask, attention_mask, state, torch.tensor([0, 2]), noise


def test_dit_blocks_time_encoder_and_output_match_lerobots(head):
    """Our DiT's state dict is LeRobot's (Isaac-GR00T's) key for key; each block, cross and self, gives its output."""
    cfg = head.cfg
    theirs = _randomise(_lerobot_dit(cfg), 3)
    ours = head.model
    missing, unexpected = ours.load_state_dict(theirs.state_dict(), strict=True)
    assert not missing and not unexpected
    vl, image_mask, attention_mask, *_ = _inputs(cfg)
    g = torch.Generator().manual_seed(5)
    x = torch.randn(2, 1 + cfg.action_horizon, cfg.input_embedding_dim, generator=g)
    t = torch.tensor([0, 750])
    with torch.no_grad():
        temb = ours.timestep_encoder(t)
        assert (temb - theirs.timestep_encoder(t)).abs().max() < TOL
        ctx = ours.context(vl, image_mask, attention_mask)
        for i, (a, b) in enumerate(zip(ours.transformer_blocks, theirs.transformer_blocks)):
            if i % 2:
                want = b(x, temb=temb)
                got = a(x, temb)
            else:  # LeRobot's block hands `attention_mask` to the cross-attention: the mask of the tokens attended
                want = b(x, attention_mask=ctx[i][2], encoder_hidden_states=vl, temb=temb)
                got = a(x, temb, ctx[i][:2], ctx[i][2])
            assert (got - want).abs().max() < TOL, i


def test_per_embodiment_projections_match_lerobots(head):
    from lerobot.policies.groot.action_head.flow_matching_action_head import (
        CategorySpecificMLP, MultiEmbodimentActionEncoder)

    cfg = head.cfg
    ids = torch.tensor([2, 0])
    g = torch.Generator().manual_seed(7)
    pairs = [(head.state_encoder, CategorySpecificMLP(cfg.max_num_embodiments, cfg.max_state_dim, cfg.hidden_size,
                                                      cfg.input_embedding_dim), (torch.randn(2, 1, cfg.max_state_dim, generator=g), ids)),
             (head.action_decoder, CategorySpecificMLP(cfg.max_num_embodiments, cfg.hidden_size, cfg.hidden_size,
                                                       cfg.max_action_dim), (torch.randn(2, 5, cfg.hidden_size, generator=g), ids)),
             (head.action_encoder, MultiEmbodimentActionEncoder(cfg.max_action_dim, cfg.input_embedding_dim,
                                                                cfg.max_num_embodiments),
              (torch.randn(2, 5, cfg.max_action_dim, generator=g), torch.tensor([250, 500]), ids))]
    for ours, theirs, args in pairs:
        _randomise(theirs, 11)
        assert set(ours.state_dict()) == set(theirs.state_dict())
        saved = {k: v.clone() for k, v in ours.state_dict().items()}
        ours.load_state_dict(theirs.state_dict(), strict=True)
        with torch.no_grad():
            assert (ours(*args) - theirs(*args)).abs().max() < TOL, type(theirs).__name__
        ours.load_state_dict(saved)


def _restated_get_action(head: GrootActionHead, theirs_dit, vl, image_mask, attention_mask, state, ids, noise):
    """Isaac-GR00T's `Gr00tN1d6ActionHead.get_action` and `AlternateVLDiT.forward`, re-stated from its source over
    LeRobot's DiT modules: the masks per block, the time buckets, the state token first, the Euler update."""
    cfg = head.cfg
    vl = head.vlln(vl)
    state_features = head.state_encoder(state, ids)
    actions = noise
    image_attention_mask = image_mask & attention_mask
    non_image_attention_mask = (~image_mask) & attention_mask
    dt = 1.0 / cfg.num_inference_timesteps
    for t in range(cfg.num_inference_timesteps):
        t_discretized = int(t / float(cfg.num_inference_timesteps) * cfg.num_timestep_buckets)
        timesteps = torch.full((noise.shape[0],), fill_value=t_discretized)
        features = head.action_encoder(actions, timesteps, ids)
        features = features + head.position_embedding(torch.arange(features.shape[1])).unsqueeze(0)
        h = torch.cat((state_features, features), dim=1)
        temb = theirs_dit.timestep_encoder(timesteps)
        for idx, block in enumerate(theirs_dit.transformer_blocks):
            if idx % 2 == 1:
                h = block(h, attention_mask=None, encoder_hidden_states=None, temb=temb)
            else:
                mask = non_image_attention_mask if idx % (2 * cfg.attend_text_every_n_blocks) == 0 else image_attention_mask
                h = block(h, attention_mask=mask, encoder_hidden_states=vl, temb=temb)
        shift, scale = theirs_dit.proj_out_1(torch.nn.functional.silu(temb)).chunk(2, dim=1)
        h = theirs_dit.norm_out(h) * (1 + scale[:, None]) + shift[:, None]
        pred = head.action_decoder(theirs_dit.proj_out_2(h), ids)
        actions = actions + dt * pred[:, -cfg.action_horizon:]
    return actions


def test_whole_head_matches_a_restatement_of_isaac_groots_loop(head):
    """What the pieces do not check: which blocks read the text and which the image tokens, the padding mask, the
    time buckets per step, the state token's place and the Euler integration over the 4 steps."""
    cfg = head.cfg
    theirs = _randomise(_lerobot_dit(cfg), 13)
    head.model.load_state_dict(theirs.state_dict(), strict=True)
    _randomise(head.vlln, 17)
    inputs = _inputs(cfg)
    with torch.no_grad():
        want = _restated_get_action(head, theirs, *inputs)
        got = head.get_action(*inputs)
    assert got.shape == (2, cfg.action_horizon, cfg.max_action_dim)
    assert (got - want).abs().max() < TOL
    # the two cross-attention kinds read different tokens: swapping the image mask changes the chunk
    vl, image_mask, *rest = inputs
    with torch.no_grad():
        assert (head.get_action(vl, ~image_mask, *rest) - got).abs().max() > 1e-3


def test_hoisted_cross_attention_keys_and_values_are_bit_identical(head):
    inputs = _inputs(head.cfg, seed=4)
    calls = []
    for b in head.model.transformer_blocks:
        b.attn1.to_k.register_forward_hook(lambda *_: calls.append(1))
    try:
        with torch.no_grad():
            calls.clear()
            hoisted = head.get_action(*inputs)
            per_call = len(calls)
            calls.clear()
            every_step = head.get_action(*inputs, hoist=False)
            per_step = len(calls)
    finally:
        for b in head.model.transformer_blocks:
            b.attn1.to_k._forward_hooks.clear()
    assert torch.equal(hoisted, every_step)
    cross = sum(b.cross for b in head.model.transformer_blocks)
    # cross blocks project the VLM tokens once per call; self blocks project their own rows at every step
    assert per_call == cross + (head.cfg.num_layers - cross) * head.cfg.num_inference_timesteps
    assert per_step == head.cfg.num_layers * head.cfg.num_inference_timesteps


def test_named_sizes_and_refusals():
    n16 = groot_config("groot_n16")
    assert (n16.num_layers, n16.input_embedding_dim, n16.backbone_embedding_dim, n16.num_inference_timesteps) == (32, 1536, 2048, 4)
    assert [n16.cross_attends_text(i) for i in (0, 2, 4, 6)] == [True, False, True, False]
    assert groot_config("groot_bench").input_embedding_dim == 1536 and groot_config("groot_bench").num_layers == 8
    with pytest.raises(ConfigError, match="unknown GR00T config 'huge'"):
        groot_config("huge")
    with pytest.raises(ConfigError, match="num_heads × head_dim"):
        GrootConfig(name="bad", num_heads=3)


def test_truncated_language_model_matches_transformers_qwen3(head):
    """Eagle's LLM: transformers' Qwen3Model with the same weights, its last hidden state (after the final norm, as
    Eagle's `hidden_states[-1]`), causal, with right padding in the second sample."""
    from transformers import Qwen3Config
    from transformers import Qwen3Model as HFQwen3

    from runtime.groot.model import Qwen3Model

    cfg = head.cfg
    hf_cfg = Qwen3Config(vocab_size=cfg.vocab_size, hidden_size=cfg.backbone_embedding_dim,
                         intermediate_size=cfg.llm_mlp_dim, num_hidden_layers=cfg.llm_layers,
                         num_attention_heads=cfg.llm_heads, num_key_value_heads=cfg.llm_kv_heads,
                         head_dim=cfg.llm_head_dim, rope_theta=cfg.rope_theta, rms_norm_eps=cfg.rms_eps,
                         attn_implementation="eager")
    theirs = _randomise(HFQwen3(hf_cfg), 19).eval()
    ours = Qwen3Model(cfg)
    missing, unexpected = ours.load_state_dict(theirs.state_dict(), strict=True)
    assert not missing and not unexpected
    g = torch.Generator().manual_seed(23)
    ids = torch.randint(0, cfg.vocab_size, (2, 9), generator=g)
    mask = torch.ones(2, 9, dtype=torch.bool)
    mask[1, 6:] = False
    with torch.no_grad():
        embeds = theirs.embed_tokens(ids)
        want = theirs(inputs_embeds=embeds, attention_mask=mask.long()).last_hidden_state
        got = ours(embeds, mask)
    assert (got - want).abs().max() < TOL
    assert (got[1, :6] - ours(embeds[1:, :6], mask[1:, :6])[0]).abs().max() < TOL  # padding changes no real row


def test_vision_tower_matches_transformers_siglip2_at_a_non_square_grid(head):
    """SigLIP2 at native aspect: transformers' Siglip2VisionModel (NaFlex, no pooling head) on the same patches,
    its 4 × 4 position grid resized to 6 × 8 patches."""
    from transformers import Siglip2VisionConfig, Siglip2VisionModel

    from runtime.groot.model import SiglipTower, patchify

    cfg = head.cfg
    hf = Siglip2VisionModel(Siglip2VisionConfig(
        hidden_size=cfg.vit_hidden, intermediate_size=cfg.vit_mlp_dim, num_hidden_layers=cfg.vit_layers,
        num_attention_heads=cfg.vit_heads, patch_size=cfg.patch_size, num_patches=cfg.vit_grid ** 2,
        layer_norm_eps=cfg.vit_eps, vision_use_head=False, attn_implementation="eager"))
    theirs = _randomise(hf, 29).eval().vision_model
    ours = SiglipTower(cfg)
    missing, unexpected = ours.load_state_dict(theirs.state_dict(), strict=True)
    assert not missing and not unexpected
    images = torch.randn(2, 3, 6 * cfg.patch_size, 8 * cfg.patch_size, generator=torch.Generator().manual_seed(31))
    patches = patchify(images, cfg.patch_size)
    with torch.no_grad():
        want = theirs(patches, torch.ones(2, 48, dtype=torch.long), torch.tensor([[6, 8], [6, 8]])).last_hidden_state
        got = ours(images)
    assert got.shape == (2, 48, cfg.vit_hidden) and (got - want).abs().max() < TOL


def test_connector_tokens_follow_eagles_pixel_shuffle_back(head):
    """2 × 2 unshuffle as Eagle's `pixel_shuffle_back` writes it (per image: [h·w, C] → [C, h, w] → unshuffle), and
    the image tokens written over the placeholders, in order."""
    from runtime.groot.model import EagleBackbone, pixel_unshuffle_tokens

    cfg = head.cfg
    g = torch.Generator().manual_seed(37)
    x = torch.randn(2, 6 * 8, cfg.vit_hidden, generator=g)
    want = torch.stack([torch.nn.functional.pixel_unshuffle(sl.transpose(0, 1).reshape(-1, 6, 8)[None], 2)[0]
                        .flatten(1).transpose(0, 1) for sl in x])
    assert torch.equal(pixel_unshuffle_tokens(x, 6, 8, 2), want)
    backbone = _randomise(EagleBackbone(cfg, image_token_index=cfg.vocab_size - 1), 41).eval()
    images = torch.randn(2, 3, 6 * cfg.patch_size, 8 * cfg.patch_size, generator=g)
    ids = torch.randint(0, cfg.vocab_size - 1, (1, 40), generator=g)
    ids[0, 3:15] = ids[0, 20:32] = cfg.vocab_size - 1  # two images, 12 tokens each
    mask = torch.ones(1, 40, dtype=torch.bool)
    with torch.no_grad():
        feats, image_mask = backbone(ids, mask, images)
        embeds = backbone.language_model.embed_tokens(ids)
        embeds[0, 3:15], embeds[0, 20:32] = backbone.image_tokens(images[:1])[0], backbone.image_tokens(images[1:])[0]
        assert torch.equal(feats, backbone.language_model(embeds, mask))
    assert image_mask.sum() == 24 and feats.shape == (1, 40, cfg.backbone_embedding_dim)
    from runtime.errors import ObservationError
    with pytest.raises(ObservationError, match="24 image placeholders, its images make 12 tokens"):
        backbone(ids, mask, images[:1])


def test_isaac_layout_loads_strictly_and_refuses_what_does_not_fit():
    from runtime.errors import CheckpointError
    from runtime.groot.checkpoint import isaac_keys, load_isaac_state_dict
    from runtime.groot.model import GrootN16

    a, b = GrootN16.from_config("groot_tiny", seed=1), GrootN16.from_config("groot_tiny", seed=2)
    theirs = isaac_keys(a)
    assert {k.split(".")[0] for k in theirs} == {"backbone", "action_head"}
    assert any(k.startswith("backbone.model.vision_model.vision_model.") for k in theirs)
    theirs["backbone.model.language_model.lm_head.weight"] = torch.zeros(3)  # present in Isaac's, never used
    load_isaac_state_dict(b, theirs)
    cfg = a.cfg
    g = torch.Generator().manual_seed(43)
    ids = torch.randint(0, cfg.vocab_size - 1, (1, 20), generator=g)
    ids[0, 2:14] = cfg.vocab_size - 1
    args = (ids, torch.ones(1, 20, dtype=torch.bool), torch.randn(1, 3, 6 * cfg.patch_size, 8 * cfg.patch_size, generator=g),
            torch.randn(1, 1, cfg.max_state_dim, generator=g), torch.tensor([1]),
            torch.randn(1, cfg.action_horizon, cfg.max_action_dim, generator=g))
    assert torch.equal(a.get_action(*args), b.get_action(*args))
    broken = dict(theirs)
    del broken["action_head.model.proj_out_2.weight"]
    broken["action_head.extra.weight"] = torch.zeros(1)
    broken["backbone.model.mlp1.1.weight"] = torch.zeros(2, 2)
    with pytest.raises(CheckpointError) as e:
        load_isaac_state_dict(b, broken, "ckpt/")
    msg = str(e.value)
    assert "missing keys: action_head.model.proj_out_2.weight" in msg and "unexpected keys: action_head.extra.weight" in msg
    assert "wrong shapes: backbone.mlp1.1.weight (2, 2)" in msg and "\n" not in msg


def test_action_cache_is_exact_at_ratio_one_and_evaluates_the_masks_between_anchors():
    from runtime.groot.caches import CachedGrootHead

    head = GrootActionHead.from_config("groot_tiny", seed=5)
    cached = CachedGrootHead(head)
    ref = _inputs(head.cfg, seed=6)
    cur = _inputs(head.cfg, seed=6)
    cur = (cur[0] + 0.05 * torch.randn(cur[0].shape, generator=torch.Generator().manual_seed(8)), *cur[1:])
    dense, _ = cached.get_action(*cur)
    assert torch.equal(dense, head.get_action(*cur))  # wrappers pass through without an entry
    full = cached.reference(*ref, rho_n=1.0)
    out, _ = cached.get_action(*cur, entry=full, rho_n=1.0)
    assert (out - dense).abs().max() < TOL
    entry = cached.reference(*ref, rho_n=0.5)
    out, used = cached.get_action(*cur, entry=entry, rho_n=0.5)
    F_ = head.cfg.mlp_dim
    assert all(u == {0: F_, 1: F_ // 2, 2: F_, 3: F_ // 2} for u in used)  # anchors 0 and 2 dense
    assert 0 < (out - dense).abs().max() and torch.isfinite(out).all()
    assert not any(w.state for w in cached.wrappers)


def _backbone_call(cfg: GrootConfig, seed: int = 0, images=None):
    """A batch-1 prompt: 3 text tokens, two 16² images (2 × 2 tokens each at patch 4), 5 text tokens."""
    g = torch.Generator().manual_seed(seed)
    ids = torch.randint(0, cfg.vocab_size - 1, (1, 16), generator=g)
    ids[0, 3:11] = cfg.vocab_size - 1
    imgs = torch.randn(2, 3, 16, 16, generator=g) if images is None else images
    return ids, torch.ones(1, 16, dtype=torch.bool), imgs


def test_context_cache_recomputes_drifted_image_rows_and_is_exact_where_nothing_drifted():
    from runtime.groot.caches import CachedGrootBackbone
    from runtime.groot.model import GrootN16

    cfg = groot_config("groot_tiny")
    model = GrootN16.from_config(cfg, seed=2)
    cached = CachedGrootBackbone(model.backbone)
    ids, mask, images = _backbone_call(cfg)
    dense, image_mask, rows = cached(ids, mask, images)
    assert rows == [16, 16] and int(image_mask.sum()) == 8
    same = cached.reference(ids, mask, images)
    assert len(same.x_ref) == cfg.llm_layers and same.x_ref[0].shape == (8, cfg.backbone_embedding_dim)
    # the reference is this very call: every reused row is exact, so a prefill at any ρp is the dense one
    for rho_p in (0.25, 1.0):
        got, _, rows = cached(ids, mask, images, entry=same, rho_p=rho_p)
        assert (got - dense).abs().max() <= TOL and rows == [8 + round(8 * rho_p)] * cfg.llm_layers
    # a reference with moved images: ρp = 1 recomputes every row (exact); fewer rows approximate, closer with more
    g = torch.Generator().manual_seed(5)
    moved = cached.reference(ids, mask, images + 0.3 * torch.randn(images.shape, generator=g))
    errors = []
    for rho_p in (0.25, 0.5, 1.0):
        got, _, rows = cached(ids, mask, images, entry=moved, rho_p=rho_p)
        errors.append(((got - dense).norm() / dense.norm()).item())
    assert errors[-1] <= TOL and errors[0] >= errors[1] > errors[2] and errors[0] > 1e-4
    assert all(w.state is None for w in cached.wrappers)  # a call leaves no state behind


def test_context_cache_refuses_an_entry_of_another_model_or_prompt():
    from runtime.errors import CacheEntryError
    from runtime.groot.caches import CachedGrootBackbone
    from runtime.groot.model import GrootN16

    cfg = groot_config("groot_tiny")
    cached = CachedGrootBackbone(GrootN16.from_config(cfg).backbone)
    ids, mask, images = _backbone_call(cfg)
    entry = cached.reference(ids, mask, images)
    other = CachedGrootBackbone(GrootN16.from_config(cfg.replace(llm_mlp_dim=32)).backbone)
    with pytest.raises(CacheEntryError, match="rebuild it for this model"):
        other(ids, mask, images, entry=entry)
    fewer = ids.clone()
    fewer[0, 3:7] = 0  # one image's tokens gone
    with pytest.raises(CacheEntryError, match="holds 8 image rows over 2 layers; this call has 4"):
        cached(fewer, mask, images[:1], entry=entry)
