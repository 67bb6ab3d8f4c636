"""Deploy-time runtime: retrieval, rerank, fallback, stall reset, the window, and failures."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from builders.rollout import PolicyActor, run_episode
from runtime.deploy import CachedPolicy, CacheManager, DeployConfig, PackIndex
from runtime.caches import CachedPi05
from runtime.observation import Observation
from runtime.policy import embedded_bundle
from runtime.ratios import PRESETS
from runtime.retrieval import cosine_topk, joint_distance, normalise_rows, retrieve
from tests.conftest import expert_pack


def test_retrieval_picks_the_planted_nearest_entry():
    rng = np.random.default_rng(0)
    keys = rng.normal(size=(50, 64))
    query = keys[17] + 0.05 * rng.normal(size=64)
    idx, cos = cosine_topk(query, normalise_rows(keys), 4)
    assert idx[0] == 17 and cos[0] > 0.99 and list(cos) == sorted(cos, reverse=True)
    allowed = np.ones(50, bool)
    allowed[17] = False
    assert 17 not in cosine_topk(query, normalise_rows(keys), 4, allowed)[0]


class _RowReads:
    """Unit keys that log which rows are read and cannot be scanned whole (no `@`)."""

    def __init__(self, keys):
        self.keys, self.read = keys, []

    def __len__(self):
        return len(self.keys)

    def __getitem__(self, i):
        self.read.append(int(i))
        return self.keys[i]


def test_retrieval_reads_only_the_allowed_keys():
    # A pack's keys are whole feature maps: a call must cost the window's rows, not the pack's.
    rng = np.random.default_rng(1)
    keys = normalise_rows(rng.normal(size=(200, 64)))
    allowed = np.zeros(200, bool)
    allowed[[3, 17, 150]] = True
    logged = _RowReads(keys)
    query = keys[17] + 0.05 * rng.normal(size=64)
    idx, cos = cosine_topk(query, logged, 2, allowed)
    assert sorted(logged.read) == [3, 17, 150]
    want_idx, want_cos = cosine_topk(query, keys[allowed], 2)
    assert list(idx) == [[3, 17, 150][j] for j in want_idx] and np.allclose(cos, want_cos)


def test_rerank_by_joint_history_changes_the_choice():
    keys = normalise_rows(np.array([[1.0, 0.0], [0.99, 0.14], [0.0, 1.0]]))
    hist = np.zeros((3, 4, 14), np.float32)
    hist[0] += 1.0  # the visually best match moved the arm elsewhere
    match = retrieve(np.array([1.0, 0.0]), np.zeros((4, 14)), keys, hist, top_t=2)
    assert match.index == 1 and list(match.candidates) == [0, 1]
    match = retrieve(np.array([1.0, 0.0]), np.ones((4, 14)), keys, hist, top_t=2)
    assert match.index == 0


def test_joint_distance_is_rms_per_arm_max_over_arms_without_grippers():
    q = np.zeros((2, 14))
    c = np.zeros((1, 2, 14))
    c[0, :, 6] = 5.0  # a gripper: ignored
    c[0, :, 7:13] = 0.5  # the second arm moved
    assert joint_distance(q, c)[0] == pytest.approx(0.5)


@pytest.fixture(scope="module")
def pack(tmp_path_factory):
    return expert_pack(tmp_path_factory.mktemp("deploy"), episodes_per_region=2)


@pytest.fixture
def bundle():
    return embedded_bundle()


def _obs_of_entry(pack, i):
    """The observation a pack entry was recorded from, rebuilt from the recorded dataset."""
    from builders.episodes import load_calls

    calls = load_calls(pack.attrs["source_dataset"]).calls
    c = calls[i]
    return Observation(c.images, c.state, c.task)


def test_first_call_uses_initial_entries_and_window_slides(pack, bundle):
    # no time budget here (it depends on measured reconstruction times); test_budget_limits_reconstruction covers it
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"], t_avl_ms=1e9), background=False)
    manager = next(iter(policy.managers.values()))
    policy.warm()
    initial = set(np.flatnonzero(pack.array("entries/initial")).tolist())
    assert set(manager.ready) == initial == manager.pinned
    i0 = sorted(initial)[3]
    out = policy.infer(_obs_of_entry(pack, i0), episode_start=True)
    r = out["rmuscle"]
    assert r["reference"] == i0 and r["hit"] and r["cosine"] > 0.99
    w = r["window"]
    ix = policy.indexes[0]
    step0 = {(int(ix.episode[i]), int(ix.step[i])) for i in w["entering"]}
    assert all(s in range(0, 5) for _, s in step0) and len({e for e, _ in step0}) == 4  # T episodes × L ahead
    manager.drain()
    assert set(w["entering"]) <= set(manager.ready)
    # the same episode's next call (same view, same joint history): the window moves on one step
    nxt = ix.position(int(ix.episode[i0]), 1)
    out = policy.infer(_obs_of_entry(pack, nxt))
    assert out["rmuscle"]["reference"] == nxt and out["rmuscle"]["hit"]
    w2 = out["rmuscle"]["window"]
    assert all(int(ix.step[i]) >= 1 for i in w2["retained"] if i not in manager.pinned)
    assert {(int(ix.episode[i]), int(ix.step[i])) for i in w2["entering"]} == {(e, 5) for e, _ in step0}
    assert w2["released"] == []  # step-0 entries are the pinned initial ones: they stay


def test_ablation_switches_turn_each_cache_off_on_hits(pack, bundle):
    obs = _obs_of_entry(pack, int(np.flatnonzero(pack.array("entries/initial"))[0]))  # retrieves itself

    def first_call(**switches):
        policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"], **switches), background=False)
        policy.warm()
        return policy.infer(obs, episode_start=True)

    dense = first_call(dense=True)["actions"]
    both, ctx, neither = first_call(), first_call(use_action=False), first_call(use_context=False, use_action=False)
    assert both["rmuscle"]["hit"] and ctx["rmuscle"]["hit"] and neither["rmuscle"]["hit"]
    assert np.allclose(neither["actions"], dense, atol=1e-6)  # a hit with both caches off is the dense call
    assert np.allclose(ctx["actions"], dense, atol=1e-4)  # reusing its own rows: the Context Cache is exact
    assert np.abs(both["actions"] - dense).max() > 1e-3  # half the expert's neurons: the Action Cache is not


def test_fallback_below_threshold_runs_the_rest_dense(pack, bundle):
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"], fallback_cosine=0.9999), background=False)
    policy.warm()
    obs = _obs_of_entry(pack, 1)
    obs = Observation({k: 255 - v for k, v in obs.images.items()}, obs.state, obs.prompt)  # an alien scene
    out = policy.infer(obs, episode_start=True)
    assert not out["rmuscle"]["hit"] and "best cosine" in out["rmuscle"]["fallback"]
    out = policy.infer(_obs_of_entry(pack, 1))  # even a perfect match later: the episode stays dense
    assert not out["rmuscle"]["hit"] and out["rmuscle"]["fallback"]
    out = policy.infer(_obs_of_entry(pack, 0), episode_start=True)  # the next episode retries
    assert out["rmuscle"]["hit"]


def test_no_pack_for_the_instruction_runs_dense_and_says_so(pack, bundle):
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"]), background=False)
    obs = _obs_of_entry(pack, 0)
    out = policy.infer(Observation(obs.images, obs.state, "juggle three balls"), episode_start=True)
    assert out["rmuscle"]["pack"] is None and out["rmuscle"]["fallback"] == "no pack serves this instruction"


def test_stall_resets_the_window(pack, bundle):
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"], max_calls=3), background=False)
    policy.warm()
    obs = _obs_of_entry(pack, 0)
    for _ in range(5):
        out = policy.infer(obs)
    assert out["rmuscle"]["stall_resets"] == 1 and policy.totals["stall_resets"] == 1


def test_background_reconstructions_run_in_threads_that_end_with_them(pack, bundle, monkeypatch):
    import runtime.deploy as deploy

    ran_in = []
    original = deploy.reconstruct_entry

    def recording(*args, **kwargs):
        ran_in.append(threading.current_thread())
        return original(*args, **kwargs)

    monkeypatch.setattr(deploy, "reconstruct_entry", recording)
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"]))  # with its background worker
    assert policy.warm(timeout_s=60)
    workers = {m.worker for m in policy.managers.values()}
    assert ran_in and not any(t in workers or t is threading.main_thread() for t in ran_in)
    policy.close()  # the worker finishes the job in hand (joining its thread), then ends
    assert not any(t.is_alive() for t in ran_in)


def test_sessions_over_one_model_share_its_lock(pack, bundle, monkeypatch):
    """One session's background reconstruction must not run inside another session's call: both
    set and capture the same FFN wrappers (before the fix each session had a lock of its own)."""
    import runtime.deploy as deploy

    inside, release = threading.Event(), threading.Event()
    original = deploy.reconstruct_entry

    def blocking(*args, **kwargs):  # runs under the model lock
        inside.set()
        release.wait(30)
        return original(*args, **kwargs)

    monkeypatch.setattr(deploy, "reconstruct_entry", blocking)
    cached = CachedPi05(bundle.model)
    reconstructing = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"]), cached=cached)
    calling = CachedPolicy(bundle, [], DeployConfig(PRESETS["default"], dense=True), cached=cached, background=False)
    try:
        assert inside.wait(30)
        done = threading.Event()
        threading.Thread(target=lambda: (calling.infer(_obs_of_entry(pack, 0), episode_start=True), done.set()),
                         daemon=True).start()
        assert not done.wait(0.5)  # the call waits for the reconstruction in hand
        release.set()
        assert done.wait(60)
    finally:
        release.set()
        reconstructing.close()


def test_reconstruction_failure_never_reaches_a_call(pack, bundle, monkeypatch):
    original = pack.compact_inputs
    bad = int(np.flatnonzero(pack.array("entries/initial"))[2])

    def flaky(i):
        if i == bad:
            raise OSError("disk error")
        return original(i)

    monkeypatch.setattr(pack, "compact_inputs", flaky)
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"]), background=False)
    policy.warm()
    manager = next(iter(policy.managers.values()))
    assert bad in manager.failed and bad not in manager.ready
    out = policy.infer(_obs_of_entry(pack, bad), episode_start=True)
    assert out["rmuscle"]["reference"] != bad  # the failed entry is never used
    dense = CachedPolicy(bundle, [], DeployConfig(PRESETS["default"], dense=True), background=False)
    dense_out = dense.infer(_obs_of_entry(pack, bad), episode_start=True)
    if not out["rmuscle"]["hit"]:
        assert np.allclose(out["actions"], dense_out["actions"])


def test_slow_reconstruction_means_dense_within_the_wait_bound(pack, bundle, monkeypatch):
    original = pack.compact_inputs

    def slow(i):  # slow storage: the read happens outside the model lock
        time.sleep(3.0)
        return original(i)

    monkeypatch.setattr(pack, "compact_inputs", slow)
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"], wait_ms=30), background=True)
    try:
        t = time.perf_counter()
        out = policy.infer(_obs_of_entry(pack, 0), episode_start=True)
        # the call waited its 30 ms bound, not for the 3 s read (generous: the machine may be loaded)
        assert time.perf_counter() - t < 2.0
        assert not out["rmuscle"]["hit"] and out["rmuscle"]["fallback"] == "no initial entry ready yet"
    finally:
        policy.close()


def test_budget_limits_reconstruction(pack, bundle):
    cfg = DeployConfig(PRESETS["default"], memory_cap_bytes=10_000, t_avl_ms=100)
    ix = PackIndex(pack)
    import threading

    m = CacheManager(ix, CachedPi05(bundle.model), cfg, background=False)
    m.entry_bytes, m.rec_ms = 4_000, 30.0
    assert m.budget(20) == 2  # memory: ⌊10000 / 4000⌋
    m.entry_bytes = 100
    assert m.budget(20) == 3  # time: ⌊(100 − 0) / 30⌋
    plan = m.set_window(list(range(10)))
    assert len(plan["entering"]) == 3 and len(plan["deferred"]) == 7


def test_cached_episode_runs_closed_loop(pack, bundle):
    from builders.workstation import StationConfig

    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"]))
    try:
        policy.warm()
        ep = run_episode(StationConfig(task="bottle_to_pad", image_size=56, cameras=bundle.spec.cameras, max_steps=60),
                         PolicyActor(policy), seed=123, region=1, n_action_steps=10)
        hits = [i["rmuscle"]["hit"] for i in ep.call_info]
        assert 1 <= ep.calls <= 6 and hits[0]
        # every call either used a reference or says why it ran dense (the policy may leave the references' states)
        assert all(i["rmuscle"]["hit"] or i["rmuscle"]["fallback"] for i in ep.call_info)
    finally:
        policy.close()


def test_pack_carries_a_fallback_threshold_calibrated_on_its_own_episodes(pack):
    """Two episodes of the same scenes score what the pack's entries score against each other's, so
    the threshold sits below those scores (capped at the paper's 0.8) and deploy uses it by default."""
    from runtime.deploy import PackIndex
    from runtime.retrieval import calibrate_fallback_cosine

    cal = pack.attrs["retrieval"]
    assert 0 < cal["fallback_cosine"] <= 0.8 and cal["fallback_cosine"] <= cal["first_call_median"]
    assert PackIndex(pack).fallback_cosine == cal["fallback_cosine"]
    rng = np.random.default_rng(0)
    centre = rng.normal(size=64)
    near = centre + 0.3 * rng.normal(size=(40, 64))  # 8 episodes of 5 calls around one scene
    episode, initial = np.repeat(np.arange(8), 5), np.tile([True, False, False, False, False], 8)
    tight = calibrate_fallback_cosine(near, episode, initial)["fallback_cosine"]
    spread = calibrate_fallback_cosine(centre + 3.0 * rng.normal(size=(40, 64)), episode, initial)["fallback_cosine"]
    assert tight == 0.8 and spread < 0.5  # similar scenes keep the paper's threshold; spread-out ones lower it
    assert calibrate_fallback_cosine(near[:5], episode[:5], initial[:5])["fallback_cosine"] == 0.8  # one episode


def test_settle_waits_for_queued_reconstructions_and_gathers(pack, bundle):
    """An evaluation's robot executes instantly; `settle` gives the window the chunk's execution time."""
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"], t_avl_ms=1e9))
    try:
        assert policy.warm(timeout_s=60)
        i0 = int(np.flatnonzero(pack.array("entries/initial"))[0])
        out = policy.infer(_obs_of_entry(pack, i0), episode_start=True)
        assert out["rmuscle"]["hit"] and out["rmuscle"]["window"]["entering"]
        assert policy.settle(60_000)
        manager = next(iter(policy.managers.values()))
        assert manager.pending == 0 and manager.queue.empty() and not manager.queued
        assert set(out["rmuscle"]["window"]["entering"]) <= set(manager.ready)
        assert manager.prepared  # the prefetched gather ran too
    finally:
        policy.close()
