"""Both caches inside X-VLA's denoising loop: exact at ratio 1, the row and neuron counts the
ratios ask for, and refusals of entries that do not fit the call."""

from __future__ import annotations

import copy

import pytest
import torch

from runtime.caches import drift, select_rows
from runtime.errors import CacheEntryError
from runtime.ratios import PRESETS, Ratios, top_count
from runtime.xvla.model import XVLA
from runtime.xvla.config import xvla_config, xvla_entry_nbytes
from runtime.xvla.caches import CachedXVLA, compact_from_call, compact_call, reconstruct_xvla_entry
from tests.runtime.test_xvla import xvla_inputs


@pytest.fixture(scope="module")
def setup():
    model = XVLA.from_config("xvla_tiny", seed=0)
    ids, images, mask, domain, proprio = xvla_inputs(model.cfg, batch=1)
    with torch.no_grad():
        ref_ctx = model.encode(ids, images, mask)
        ref = compact_from_call(ref_ctx, proprio, domain, model.draw_noise(1, torch.Generator().manual_seed(2)))
        # the current call: the same scene a little moved, fresh noise
        moved = images + 0.1 * torch.randn(images.shape, generator=torch.Generator().manual_seed(3))
        ctx = model.encode(ids, moved, mask)
    noise = model.draw_noise(1, torch.Generator().manual_seed(4))
    cached = CachedXVLA(model)
    return model, cached, ref, (ctx, proprio, domain, noise)


def test_ratio_one_is_the_dense_call(setup):
    model, cached, ref, call = setup
    entry = reconstruct_xvla_entry(model, ref, rho_n=1.0)
    dense = model.denoise(*call)
    out, stats = cached.denoise(*call, entry, Ratios(1.0, 1.0))
    assert (out - dense).abs().max().item() < 1e-5
    alone, _ = cached.denoise(*call, entry, Ratios(1.0, 1.0), use_action=False)
    assert torch.equal(alone, dense)  # every row kept: the sparse step is the dense step, bit for bit
    V = stats.context_rows
    assert all(r == {s: V for s in range(10)} for r in stats.rows_recomputed)


def test_each_cache_alone_at_ratio_one_is_exact(setup):
    model, cached, ref, call = setup
    entry = reconstruct_xvla_entry(model, ref, rho_n=1.0)
    dense = model.denoise(*call)
    for ctx_on, act_on in ((True, False), (False, True)):
        out, _ = cached.denoise(*call, entry, Ratios(1.0, 1.0), use_context=ctx_on, use_action=act_on)
        assert (out - dense).abs().max().item() < 1e-5, (ctx_on, act_on)


def test_presets_recompute_what_their_ratios_ask(setup):
    model, cached, ref, call = setup
    cfg = model.cfg
    entry = reconstruct_xvla_entry(model, ref, rho_n=0.75)
    dense = model.denoise(*call)
    for name, r in PRESETS.items():
        out, stats = cached.denoise(*call, entry, r)
        k, kn = top_count(r.rho_p, stats.context_rows), top_count(r.rho_n, cfg.mlp_dim)
        for rows, neurons in zip(stats.rows_recomputed, stats.neurons_used):
            assert set(rows.values()) == {k}
            assert neurons[0] == neurons[5] == cfg.mlp_dim  # the groups' dense anchors
            assert {neurons[s] for s in (1, 2, 3, 4, 6, 7, 8, 9)} == {kn}
        assert torch.isfinite(out).all() and out.shape == dense.shape
        assert (out - dense).abs().max().item() > 0  # something was reused, so the path ran
    assert not any(w.state for w in cached.wrappers)  # calls leave the model dense


def test_reference_call_itself_is_reproduced_at_any_ratio(setup):
    """Against its own reference, drift is zero where rows are reused: the context cache alone is exact."""
    model, cached, ref, _ = setup
    entry = reconstruct_xvla_entry(model, ref, rho_n=0.5)
    ctx, proprio, domain, noise = compact_call(model, ref)
    dense = model.denoise(ctx, proprio, domain, noise)
    out, _ = cached.denoise(ctx, proprio, domain, noise, entry, Ratios(0.2, 0.5), use_action=False)
    assert (out - dense).abs().max().item() < 1e-5


def test_entries_that_do_not_fit_are_refused(setup):
    model, cached, ref, call = setup
    entry = reconstruct_xvla_entry(model, ref, rho_n=0.5)
    with pytest.raises(CacheEntryError, match="exceeds the 0.5"):
        cached.denoise(*call, entry, Ratios(0.4, 0.75))
    with pytest.raises(CacheEntryError, match="steps"):
        cached.denoise(*call, entry, Ratios(0.4, 0.5), steps=4)
    other = XVLA.from_config(xvla_config("xvla_tiny").replace(depth=3), seed=0)
    with pytest.raises(CacheEntryError, match="rebuild the entry"):
        CachedXVLA(other).denoise(*call, entry, Ratios(0.4, 0.5))
    with pytest.raises(CacheEntryError, match="batch 1"):
        cached.denoise(call[0], call[1], call[2], torch.cat([call[3]] * 2), entry, Ratios(0.4, 0.5))


def test_compact_entry_is_small_and_sixteen_bit(setup):
    model, _, ref, _ = setup
    small = ref.half()
    assert small.vlm_features.dtype == torch.float16
    assert small.nbytes() < ref.nbytes()
    rebuilt = reconstruct_xvla_entry(model, small, rho_n=0.5)
    cfg = model.cfg
    assert rebuilt.k_ref.shape[:2] == (cfg.depth - 1, cfg.num_steps)
    assert rebuilt.nbytes() == xvla_entry_nbytes(cfg, rebuilt.rows_ref.shape[0] - cfg.len_soft_prompts, 4, 0.5)


def test_skipped_rows_lend_the_references_keys_and_kept_rows_their_own(setup):
    """Token sparsity: the kept rows are the most drifted, only they (with the action rows) run through the
    blocks, and the skipped rows enter later blocks only as the reference's keys and values. The soft prompts
    are ranked too: the reference's own rows at block 0 (the same domain), they are skipped first."""
    model, cached, ref, call = setup
    cfg = model.cfg
    entry = reconstruct_xvla_entry(model, ref, rho_n=0.5)
    r = Ratios(0.4, 0.5)
    seen = []
    ffn = model.transformer.blocks[1].mlp.inner
    ffn.recorder = lambda _m, x, h, y: seen.append(x.shape[1])
    try:
        out, stats = cached.denoise(*call, entry, r, use_action=False)
    finally:
        ffn.recorder = None
    R = stats.context_rows
    V = R - cfg.len_soft_prompts
    k = top_count(r.rho_p, R)
    assert set(seen) == {cfg.chunk_size + k} and len(seen) == cfg.num_steps
    rows = model.transformer.step_invariant(model.transformer.project_context(call[0], call[2]), call[2],
                                            cfg.chunk_size).rest[0]
    assert torch.equal(rows[V:], entry.rows_ref[V:])  # the prompts: drift 0
    kept = select_rows(drift(rows, entry.rows_ref), k)
    assert int(kept.max()) < V  # k < V here, so no prompt is kept
    skipped = torch.tensor([i for i in range(R) if i not in set(kept.tolist())])
    assert set(range(V, R)) <= set(skipped.tolist())
    for rows_changed, changes in ((kept, False), (skipped, True)):
        poisoned = copy.copy(entry)
        poisoned.k_ref, poisoned.v_ref = entry.k_ref.clone(), entry.v_ref.clone()
        poisoned.k_ref[:, :, :, rows_changed] += 1.0
        again, _ = cached.denoise(*call, poisoned, r, use_action=False)
        assert torch.equal(again, out) != changes, rows_changed


def test_step_skipping_follows_the_reference_and_spares_the_anchors(setup):
    """rMuscle with step skipping: the reference's dense replay records how far each step moved its prediction;
    the least-moving steps, never step 0 or an anchor, reuse the call's previous prediction. Every row kept,
    that is the dense loop with those steps reused, bit for bit."""
    from runtime.flow import ReuseSteps
    from runtime.xvla.caches import skipped_steps

    model, cached, ref, call = setup
    entry = reconstruct_xvla_entry(model, ref, rho_n=1.0)
    change = entry.step_change
    assert change.shape == (10,) and change[0] == float("inf") and bool((change[1:] > 0).all())
    free = [s for s in range(1, 10) if s not in (0, 5)]
    want = sorted(sorted(free, key=lambda s: float(change[s]))[:4])
    assert sorted(skipped_steps(change, 4, {0, 5})) == want
    out, stats = cached.denoise(*call, entry, Ratios(1.0, 1.0), use_action=False, skip_steps=4)
    assert stats.steps_skipped == want
    assert all(set(r) == set(range(10)) - set(want) for r in stats.rows_recomputed)
    assert torch.equal(out, model.denoise(*call, step_hook=ReuseSteps(want)))
    plain, _ = cached.denoise(*call, entry, Ratios(1.0, 1.0), use_action=False)
    assert not torch.equal(out, plain)  # the skipped steps changed the chunk
    with pytest.raises(CacheEntryError, match="only 8 of 10 steps can be skipped"):
        cached.denoise(*call, entry, PRESETS["default"], skip_steps=9)


def test_step_skipping_with_both_caches_keeps_the_group_anchors(setup):
    model, cached, ref, call = setup
    entry = reconstruct_xvla_entry(model, ref, rho_n=0.5)
    out, stats = cached.denoise(*call, entry, PRESETS["default"], skip_steps=4)
    assert len(stats.steps_skipped) == 4 and not {0, 5} & set(stats.steps_skipped)
    for neurons in stats.neurons_used:
        assert neurons[0] == neurons[5] == model.cfg.mlp_dim and not set(neurons) & set(stats.steps_skipped)
    assert torch.isfinite(out).all()
    assert not any(w.state for w in cached.wrappers)
