"""The dual-phase cache: exactness at ratio 1, each kernel against a slow obvious version,
monotone error in the ratios, and clear errors for misuse."""

from __future__ import annotations

import math

import pytest
import torch

from runtime.pi05.config import entry_nbytes
from runtime.ratios import PRESETS, Ratios, groups_for, top_count
from runtime.pi05.caches import ActionCacheFFN, CachedPi05, ContextCacheFFN, compact_from_features, expert_contributions, install_caches, reconstruct_entry, remove_caches
from runtime.caches import build_masks, contributions, drift, group_mask, select_rows
from runtime.pi05.config import from_name
from runtime.errors import CacheEntryError
from runtime.pi05.model import GemmaFFN, Pi05
from tests.conftest import make_inputs

ATOL = 1e-5


def _batch1(cfg, seed=1):
    images, img_masks, tokens, masks, noise = make_inputs(cfg, batch=1, seed=seed)
    return (images, img_masks, tokens, masks), noise


def _entry(model, inputs, noise, rho_n=1.0):
    prefix = model.prefill(*inputs, want_feature=True)
    compact = compact_from_features(prefix.vit_feature, inputs[1], inputs[2], inputs[3], model.cfg.num_cameras)
    c = expert_contributions(model, prefix, noise)
    masks = build_masks(c, rho_n, groups_for(model.cfg.num_steps))
    return reconstruct_entry(model, compact, masks, rho_n)


def _perturb(images, seed, scale=0.3):
    g = torch.Generator().manual_seed(seed)
    out = []
    for img in images:
        img = img.clone()
        _, _, H, W = img.shape
        img[:, :, : H // 2, : W // 2] += scale * torch.randn(img[:, :, : H // 2, : W // 2].shape, generator=g)
        out.append(img + 0.02 * torch.randn(img.shape, generator=g))
    return out


@pytest.fixture(scope="module")
def setup():
    model = Pi05.from_config("tiny", seed=0)
    inputs, noise = _batch1(model.cfg)
    entry = _entry(model, inputs, noise)
    return model, CachedPi05(model), inputs, noise, entry


def test_ratio_one_and_all_neurons_equals_dense(setup):
    model, cached, inputs, noise, entry = setup
    dense = model.sample_actions(*inputs, noise=noise)
    other = (_perturb(inputs[0], 3), *inputs[1:])  # a different current observation
    dense_other = model.sample_actions(*other, noise=noise)
    for x, ref in ((inputs, dense), (other, dense_other)):
        actions, stats = cached.run(x, entry, Ratios(1.0, 1.0), noise)
        assert (actions - ref).abs().max() <= ATOL
    assert stats.rows_recomputed == [stats.visual_rows + 24]  # all P visual rows + the 24 valid text rows


@pytest.mark.parametrize("depth", [1, 3, 4])
def test_caches_run_on_any_depth_not_only_as_many_layers_as_groups(depth):
    """π0.5 has 18 expert layers and 2 mask groups; the gather once looped over layers where it
    meant groups, which only worked while depth == 2 (an IndexError on any other depth)."""
    import dataclasses

    cfg = from_name("tiny")
    cfg = cfg.replace(name=f"tiny_depth{depth}", vlm=dataclasses.replace(cfg.vlm, depth=depth),
                      expert=dataclasses.replace(cfg.expert, depth=depth))
    model = Pi05.from_config(cfg, seed=0)
    inputs, noise = _batch1(cfg)
    entry = _entry(model, inputs, noise)
    assert len(entry.masks) == depth and all(len(m) == 2 for m in entry.masks)
    actions, stats = CachedPi05(model).run(inputs, entry, Ratios(1.0, 1.0), noise)
    assert (actions - model.sample_actions(*inputs, noise=noise)).abs().max() <= ATOL
    _, half = CachedPi05(model).run(inputs, entry, Ratios(0.5, 0.5), noise)
    assert all(set(n.values()) == {cfg.expert.mlp_dim, top_count(0.5, cfg.expert.mlp_dim)} for n in half.neurons_used)


def test_identical_input_context_cache_equals_dense_at_every_rho_p(setup):
    model, cached, inputs, noise, entry = setup
    dense = model.sample_actions(*inputs, noise=noise)
    for rho_p in (0.05, 0.2, 0.4, 0.6, 1.0):
        actions, stats = cached.run(inputs, entry, Ratios(rho_p, 1.0), noise, use_action=False)
        assert (actions - dense).abs().max() <= ATOL, rho_p
        assert stats.rows_recomputed[0] == top_count(rho_p, stats.visual_rows) + 24


def test_drift_and_row_selection_match_a_slow_reference():
    g = torch.Generator().manual_seed(0)
    x, x_ref = torch.randn(40, 16, generator=g), torch.randn(40, 16, generator=g)
    x[3] = 0.0  # RMS(x) = 0 → denominator clamps to 1e-6
    d = drift(x, x_ref)
    for p in range(40):
        rms_diff = math.sqrt(sum(float(v) ** 2 for v in (x[p] - x_ref[p])) / 16)
        rms_x = math.sqrt(sum(float(v) ** 2 for v in x[p]) / 16)
        assert d[p].item() == pytest.approx(rms_diff / max(rms_x, 1e-6), rel=1e-5)
    slow = sorted(range(40), key=lambda p: -d[p].item())[:13]
    assert select_rows(d, 13).tolist() == sorted(slow)


def test_context_gather_scatter_matches_per_row_reference():
    g = torch.Generator().manual_seed(1)
    ffn = GemmaFFN(8, 24)
    P, L = 12, 5
    x = torch.randn(1, P + L, 8, generator=g)
    x_ref, y_ref = torch.randn(P, 8, generator=g), torch.randn(P, 8, generator=g)
    wrapped = ContextCacheFFN(ffn, P)
    wrapped.state = (x_ref, y_ref, 5)
    with torch.no_grad():
        out = wrapped(x)
        chosen = set(select_rows(drift(x[0, :P], x_ref), 5).tolist())
        for r in range(P + L):
            expect = ffn(x[0, r : r + 1])[0] if (r >= P or r in chosen) else y_ref[r]
            assert torch.allclose(out[0, r], expect, atol=1e-6), r
    assert wrapped.rows_recomputed == 5 + L


def test_group_mask_matches_a_slow_reference():
    g = torch.Generator().manual_seed(2)
    for trial in range(5):
        c = torch.rand(5, 30, generator=g)
        k = 7
        union = set()
        for t in range(5):
            union |= set(sorted(range(30), key=lambda n: -c[t, n].item())[:k])
        slow = sorted(union, key=lambda n: -sum(c[t, n].item() for t in range(5)))[:k]
        assert group_mask(c, k).tolist() == slow


def test_contribution_score_is_wanda():
    g = torch.Generator().manual_seed(3)
    h, w = torch.randn(4, 6, generator=g), torch.randn(3, 6, generator=g)
    c = contributions(h, w)
    for n in range(6):
        expect = sum(abs(h[r, n].item()) for r in range(4)) * math.sqrt(sum(w[i, n].item() ** 2 for i in range(3)))
        assert c[n].item() == pytest.approx(expect, rel=1e-5)


def test_action_cache_step_matches_the_paper_formula():
    """ŷ_t = y_anchor + (h_t[:, M] − h_anchor[:, M]) @ W_down[:, M]ᵀ, written out slowly."""
    from runtime.pi05.caches import GatheredWeights
    from runtime.flow import FlowState

    g = torch.Generator().manual_seed(4)
    ffn = GemmaFFN(8, 32)
    flow = FlowState()
    wrapped = ActionCacheFFN(ffn, flow)
    M = torch.tensor([1, 4, 5, 9, 20, 31])
    w = GatheredWeights.gather(ffn, M)
    wrapped.state = {0: (0, w), 1: (0, w), 2: (0, w)}
    wrapped.anchors = {0}
    x0, x1 = torch.randn(1, 3, 8, generator=g), torch.randn(1, 3, 8, generator=g)
    with torch.no_grad():
        flow.step = 0
        y0 = wrapped(x0)
        flow.step = 1
        y1 = wrapped(x1)
        h0, h1 = ffn.activation(x0), ffn.activation(x1)
        expect = ffn(x0) + (h1[..., M] - h0[..., M]) @ ffn.down_proj.weight[:, M].T
    assert torch.allclose(y0, ffn(x0))  # anchor is dense
    assert torch.allclose(y1, expect, atol=1e-6)
    assert wrapped.neurons_used == {0: 32, 1: 6}


def test_error_shrinks_as_ratios_grow_on_average_over_seeds():
    model = Pi05.from_config("tiny", seed=0)
    cached = CachedPi05(model)
    ladder = [Ratios(0.1, 0.1), PRESETS["fast"], PRESETS["default"], PRESETS["slow"], Ratios(1.0, 1.0)]
    errors = torch.zeros(len(ladder))
    for seed in range(4):
        inputs, noise = _batch1(model.cfg, seed=10 + seed)
        entry = _entry(model, inputs, noise, rho_n=1.0)
        current = (_perturb(inputs[0], 100 + seed), *inputs[1:])
        dense = model.sample_actions(*current, noise=noise)
        for i, r in enumerate(ladder):
            actions, _ = cached.run(current, entry, r, noise)
            errors[i] += ((actions - dense).norm() / dense.norm()).item()
    assert all(errors[i] > errors[i + 1] for i in range(len(ladder) - 1)), errors.tolist()
    assert errors[-1] / 4 <= 1e-5


def test_one_entry_serves_any_rho_n_up_to_its_own(setup):
    model, cached, inputs, noise, _ = setup
    entry = _entry(model, inputs, noise, rho_n=0.5)
    _, stats = cached.run(inputs, entry, PRESETS["fast"], noise)
    assert stats.neurons_used[0][1] == top_count(0.25, model.cfg.expert.mlp_dim) and stats.neurons_used[0][0] == 64
    with pytest.raises(CacheEntryError, match=r"rho_n 0.75 exceeds the 0.5 its masks were built with"):
        cached.run(inputs, entry, PRESETS["slow"], noise)


def test_bad_ratios_are_rejected():
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(CacheEntryError, match=r"rho_p must be in \(0, 1\]"):
            Ratios(bad, 0.5)
    with pytest.raises(CacheEntryError, match=r"rho_n must be in \(0, 1\]"):
        Ratios(0.4, 2)


def test_entry_of_another_config_or_shape_is_rejected(setup):
    model, cached, inputs, noise, entry = setup
    other = Pi05.from_config(from_name("tiny", chunk_size=5))
    with pytest.raises(CacheEntryError, match=r"was built for model config .* rebuild the entry or pack"):
        CachedPi05(other).run(inputs, entry, PRESETS["default"], noise[:, :5])
    bad = reconstruct_entry(model, compact_from_features(model.prefill(*inputs, want_feature=True).vit_feature,
                                                         inputs[1], inputs[2], inputs[3], 2))
    bad.x_ref = [x[:-1] for x in bad.x_ref]
    with pytest.raises(CacheEntryError, match=r"layer 0: x̄/ȳ shapes \(31, 64\)/\(32, 64\), expected \(32, 64\)"):
        cached.run(inputs, bad, PRESETS["default"], noise)
    bad_mask = _entry(model, inputs, noise, rho_n=0.5)
    bad_mask.masks[0][0] = torch.tensor([0, 64])
    with pytest.raises(CacheEntryError, match=r"indices outside 0..63"):
        cached.run(inputs, bad_mask, PRESETS["default"], noise)
    two = make_inputs(model.cfg, batch=2)
    with pytest.raises(CacheEntryError, match=r"cached calls take batch 1"):
        cached.run(two[:4], entry, PRESETS["default"], two[4])


def test_install_is_idempotent_and_remove_restores(setup):
    model = Pi05.from_config("tiny", seed=0)
    first = install_caches(model)
    again = install_caches(model)
    assert [id(m) for m in first["vlm"]] == [id(m) for m in again["vlm"]]
    removed = remove_caches(model)
    assert len(removed["vlm"]) == 2 and len(removed["expert"]) == 2
    assert all(isinstance(l.ffn, GemmaFFN) for l in (*model.vlm_layers, *model.expert_layers))
    assert remove_caches(model) == {"vlm": [], "expert": []}


def test_wrappers_pass_through_outside_a_call(setup):
    model, cached, inputs, noise, entry = setup
    cached.run((_perturb(inputs[0], 9), *inputs[1:]), entry, PRESETS["fast"], noise)
    dense_again = model.sample_actions(*inputs, noise=noise)
    fresh = Pi05.from_config("tiny", seed=0).sample_actions(*inputs, noise=noise)
    assert torch.equal(dense_again, fresh)


def test_entry_size_matches_the_paper_for_pi05():
    # Paper §4.2: 17 FFN layers x [768, 2048] BF16 inputs and outputs ≈ 107 MB per call.
    assert entry_nbytes(from_name("pi05"), bytes_per_value=2) == pytest.approx(107e6, rel=0.01)
    tiny = Pi05.from_config("tiny")
    inputs, noise = _batch1(tiny.cfg)
    e = _entry(tiny, inputs, noise, rho_n=0.5)
    states = 2 * 1 * 32 * 64 * 4  # x̄ and ȳ, 1 live VLM layer, P = 32, D = 64, fp32
    masks = 2 * 2 * 32 * 8  # 2 expert layers x 2 groups x K = 32, int64 in memory
    assert e.nbytes() == states + masks
