"""Deploy-time runtime: retrieval, rerank, fallback, stall reset, the window, and failures."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from builders.rollout import PolicyActor, run_episode
from runtime.deploy import CachedPolicy, DeployConfig, Engine, PackIndex, PackRegistry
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


def _store(policy):
    return next(iter(policy.engine.stores.values()))


def test_first_call_uses_initial_entries_and_window_slides(pack, bundle):
    # no time budget here (it depends on measured reconstruction times); test_budget_limits_reconstruction covers it
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"], t_avl_ms=1e9))
    store = _store(policy)
    policy.warm()
    initial = set(np.flatnonzero(pack.array("entries/initial")).tolist())
    assert set(store.ready) == initial == store.pinned
    i0 = sorted(initial)[3]
    out = policy.infer(_obs_of_entry(pack, i0), episode_start=True)
    r = out["rmuscle"]
    assert r["reference"] == i0 and r["hit"] and r["cosine"] > 0.99
    w = r["window"]
    ix = store.index
    step0 = {(int(ix.episode[i]), int(ix.step[i])) for i in w["entering"]}
    assert all(s in range(0, 5) for _, s in step0) and len({e for e, _ in step0}) == 4  # T episodes × L ahead
    policy.settle(None)
    assert set(w["entering"]) <= set(store.ready)
    # the same episode's next call (same view, same joint history): the window moves on one step
    nxt = ix.position(int(ix.episode[i0]), 1)
    out = policy.infer(_obs_of_entry(pack, nxt))
    assert out["rmuscle"]["reference"] == nxt and out["rmuscle"]["hit"]
    w2 = out["rmuscle"]["window"]
    assert {(int(ix.episode[i]), int(ix.step[i])) for i in w2["entering"]} == {(e, 5) for e, _ in step0}
    assert all(int(ix.step[i]) == 0 for i in w2["released"])  # the step-0 positions left the window ...
    assert set(w2["released"]) <= store.pinned <= set(store.ready)  # ... but initial entries stay resident
    policy.close()


def test_ablation_switches_turn_each_cache_off_on_hits(pack, bundle):
    obs = _obs_of_entry(pack, int(np.flatnonzero(pack.array("entries/initial"))[0]))  # retrieves itself

    def first_call(**switches):
        policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"], **switches))
        policy.warm()
        return policy.infer(obs, episode_start=True)

    dense = first_call(dense=True)["actions"]
    both, ctx, neither = first_call(), first_call(use_action=False), first_call(use_context=False, use_action=False)
    assert both["rmuscle"]["hit"] and ctx["rmuscle"]["hit"] and neither["rmuscle"]["hit"]
    assert np.allclose(neither["actions"], dense, atol=1e-6)  # a hit with both caches off is the dense call
    assert np.allclose(ctx["actions"], dense, atol=1e-4)  # reusing its own rows: the Context Cache is exact
    assert np.abs(both["actions"] - dense).max() > 1e-3  # half the expert's neurons: the Action Cache is not


def test_fallback_below_threshold_runs_the_rest_dense(pack, bundle):
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"], fallback_cosine=0.9999))
    policy.warm()
    obs = _obs_of_entry(pack, 1)
    obs = Observation({k: 255 - v for k, v in obs.images.items()}, obs.state, obs.prompt)  # an alien scene
    out = policy.infer(obs, episode_start=True)
    assert not out["rmuscle"]["hit"] and "best cosine" in out["rmuscle"]["fallback"]
    out = policy.infer(_obs_of_entry(pack, 1))  # even a perfect match later: the episode stays dense
    assert not out["rmuscle"]["hit"] and out["rmuscle"]["fallback"]
    out = policy.infer(_obs_of_entry(pack, 0), episode_start=True)  # the next episode retries
    assert out["rmuscle"]["hit"]


def test_an_entry_not_reconstructed_yet_is_not_a_dissimilar_scene(pack, bundle):
    """Back to back, before the window's entries are reconstructed: the call runs dense and says why,
    and the episode keeps its chance (before, it retrieved another episode's entry, found it
    dissimilar and ran the rest of the episode dense)."""
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"], t_avl_ms=1e9))
    policy.warm()
    ix = _store(policy).index
    i0 = int(np.flatnonzero(pack.array("entries/initial"))[0])
    assert policy.infer(_obs_of_entry(pack, i0), episode_start=True)["rmuscle"]["hit"]
    nxt = ix.position(int(ix.episode[i0]), 1)
    out = policy.infer(_obs_of_entry(pack, nxt))["rmuscle"]  # no settle: step 1 is still queued
    assert not out["hit"] and "not reconstructed yet" in out["fallback"] and out["reference"] == nxt
    assert policy.session.fallback is None  # the episode is not given up
    policy.settle(None)
    out = policy.infer(_obs_of_entry(pack, ix.position(int(ix.episode[i0]), 2)))["rmuscle"]
    assert out["hit"] and out["fallback"] is None


def test_no_pack_for_the_instruction_runs_dense_and_says_so(pack, bundle):
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"]))
    obs = _obs_of_entry(pack, 0)
    out = policy.infer(Observation(obs.images, obs.state, "juggle three balls"), episode_start=True)
    assert out["rmuscle"]["pack"] is None and out["rmuscle"]["fallback"] == "no pack serves this instruction"


def test_a_stall_resets_the_episode_and_is_reported(pack, bundle):
    """The same reference retrieved more often than the task's longest episode has calls: the robot is
    stalled (paper §4.2): the episode is reset, and the reply says so."""
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"], max_calls=3))
    policy.warm()
    obs = _obs_of_entry(pack, 0)
    stalled = []
    for i in range(5):
        out = policy.infer(obs, episode_start=(i == 0))["rmuscle"]
        stalled.append(out["stalled"])
        policy.settle(None)
    assert stalled == [False, False, False, True, False] and out["stall_resets"] == 1
    assert policy.totals["stall_resets"] == 1 and policy.session.calls == 1  # counted afresh after the reset


def test_every_call_and_reconstruction_of_a_server_runs_on_its_one_thread(pack, bundle, monkeypatch):
    from runtime.pi05.runner import Pi05Runner

    ran_in = []
    original = Pi05Runner.rebuild

    def recording(*args, **kwargs):
        ran_in.append(threading.current_thread())
        return original(*args, **kwargs)

    monkeypatch.setattr(Pi05Runner, "rebuild", recording)
    engine = Engine(bundle, DeployConfig(PRESETS["default"], t_avl_ms=1e9), [pack], threaded=True)
    try:
        sessions = [engine.submit(CachedPolicy, bundle, (), None, k, engine).result(60) for k in range(3)]
        calls = [engine.submit(threading.current_thread).result(60)]
        for k, p in enumerate(sessions):
            engine.submit(p.infer, _obs_of_entry(pack, k), True).result(60)
        assert engine.settle(60_000)
        assert {t.name for t in ran_in} == {"rmuscle-infer"} and set(ran_in) == set(calls)
        assert engine.health()["sessions"] == 3
        for p in sessions:
            engine.submit(p.close).result(60)
        engine.submit(lambda: None).result(60)
        assert engine.health()["sessions"] == 0 and not _store_of(engine).holders  # windows released
    finally:
        engine.close()


def _store_of(engine):
    return next(iter(engine.stores.values()))


def test_many_sessions_with_background_work_for_hundreds_of_calls(pack, bundle):
    """Sessions calling at once through one threaded engine, windows sliding and entries reconstructed
    in the gaps: no error, every entry reconstructed once per store, every window released at the end."""
    import concurrent.futures

    engine = Engine(bundle, DeployConfig(PRESETS["default"], t_avl_ms=1e9), [pack], threaded=True)
    obs = [_obs_of_entry(pack, i) for i in range(pack.num_entries)]
    try:
        sessions = [engine.submit(CachedPolicy, bundle, (), None, k, engine).result(60) for k in range(6)]

        def robot(k):
            out = []
            for j in range(40):
                o = obs[(7 * k + j) % len(obs)]
                out.append(engine.submit(sessions[k].infer, o, j % 10 == 0).result(120)["rmuscle"])
                if j % 3 == 0:
                    engine.health()  # read from another thread while the engine works
            return out

        with concurrent.futures.ThreadPoolExecutor(6) as pool:
            replies = [r for rs in pool.map(robot, range(6)) for r in rs]
        assert len(replies) == 240 and sum(r["hit"] for r in replies) > 0
        store = _store_of(engine)
        assert engine.settle(60_000) and not store.failed and store.reconstructed >= len(store.ready)
        for p in sessions:
            engine.submit(p.close).result(60)
        engine.submit(lambda: None).result(60)
        assert not store.holders and set(store.ready) == store.pinned  # only the initial entries stay
    finally:
        engine.close()


def test_reconstruction_failure_never_reaches_a_call(pack, bundle, monkeypatch):
    """An entry whose reconstruction fails is marked and skipped; the pack stays in service (an entry
    that cannot be *read* takes the pack out: test_pack_faults)."""
    from runtime.pi05.runner import Pi05Runner

    original = Pi05Runner.rebuild
    bad = int(np.flatnonzero(pack.array("entries/initial"))[2])

    def flaky(self, stored, rho_n, entry_id):
        if entry_id == bad:
            raise RuntimeError("reconstruction failed")
        return original(self, stored, rho_n, entry_id)

    monkeypatch.setattr(Pi05Runner, "rebuild", flaky)
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"]))
    policy.warm()
    store = _store(policy)
    assert bad in store.failed and bad not in store.ready and store.out_of_service is None
    out = policy.infer(_obs_of_entry(pack, bad), episode_start=True)
    assert not out["rmuscle"]["hit"] or out["rmuscle"]["reference"] != bad  # the failed entry is never used


def test_budget_limits_reconstruction(pack, bundle):
    engine = Engine(bundle, DeployConfig(PRESETS["default"], memory_cap_bytes=10 << 20, t_avl_ms=100), [pack])
    engine.settle(None)
    used = engine.used_bytes()  # the pinned initial entries count
    engine.entry_bytes, engine.rec_ms = 4 << 20, 30.0
    assert engine.budget(20) == ((10 << 20) - used) // (4 << 20)  # memory: ⌊M_free / M_entry⌋
    engine.entry_bytes = 100
    assert engine.budget(20) == 3  # time: ⌊(100 − 0) / 30⌋
    store = _store_of(engine)
    queued, deferred = engine._queue(store, [i for i in range(pack.num_entries) if i not in store.pinned][:10])
    assert len(queued) == 3 and len(deferred) == 7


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


def test_settle_runs_queued_reconstructions_and_gathers(pack, bundle):
    """An evaluation's robot executes instantly; `settle` gives the window the chunk's execution time."""
    policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"], t_avl_ms=1e9))
    try:
        assert policy.warm(timeout_s=60)
        i0 = int(np.flatnonzero(pack.array("entries/initial"))[0])
        out = policy.infer(_obs_of_entry(pack, i0), episode_start=True)
        assert out["rmuscle"]["hit"] and out["rmuscle"]["window"]["entering"]
        store = _store(policy)
        assert policy.engine.jobs and not set(out["rmuscle"]["window"]["entering"]) <= set(store.ready)
        assert policy.settle(60_000)
        assert not policy.engine.jobs and not store.queued
        assert set(out["rmuscle"]["window"]["entering"]) <= set(store.ready)
        assert store.prepared  # the prefetched gather ran too
    finally:
        policy.close()


class _ScriptedTimer:
    """A `calibrate` timer that runs each timed function once (so the timed path must work) and
    answers the given ms in call order: context cached, context dense, action cached, action dense."""

    def __init__(self, *ms):
        self.ms, self.outputs = list(ms), []

    def __call__(self, fn):
        out = fn()
        self.outputs.append(out)
        return self.ms.pop(0)


def test_calibration_times_both_caches_on_the_served_shapes(bundle):
    import torch

    from runtime.pi05.caches import calibrate
    from runtime.ratios import groups_for

    cfg = bundle.cfg
    timer = _ScriptedTimer(2.0, 1.0, 0.5, 1.0)
    c = calibrate(bundle.model, PRESETS["default"], timer=timer)
    assert not c.context.pays and c.action.pays
    assert "context cache off (cached 2.00 ms ≥ dense 1.00 ms)" in c.describe() and "action" not in c.describe()
    ctx_cached, ctx_dense, act_cached, act_dense = timer.outputs
    assert ctx_cached.shape == ctx_dense.shape == (1, cfg.prefix_len, cfg.vlm.width)
    group = len(groups_for(cfg.num_steps)[0])  # the anchor and the group's masked steps, in order
    assert act_cached.shape == act_dense.shape == (group, 1, cfg.chunk_size, cfg.expert.width)
    assert torch.allclose(act_cached[0], act_dense[0])  # the anchor step is the dense FFN
    assert c.as_dict()["context"] == {"cached_ms": 2.0, "dense_ms": 1.0, "on": False}
    real = calibrate(bundle.model, PRESETS["fast"])  # the default timer: real medians
    assert real.context.cached_ms > 0 and real.action.dense_ms > 0


def test_a_cache_slower_than_dense_here_is_not_used(pack, bundle, monkeypatch):
    from runtime.caches import Calibration, PhaseCheck
    from runtime.pi05.runner import Pi05Runner

    obs = _obs_of_entry(pack, int(np.flatnonzero(pack.array("entries/initial"))[0]))
    monkeypatch.setattr(Pi05Runner, "calibrate", lambda self, ratios, pack: Calibration(
        ratios, PhaseCheck(cached_ms=3.0, dense_ms=1.0), PhaseCheck(cached_ms=0.5, dense_ms=1.0)))
    outs = {}
    for mode in ("on", "off"):
        policy = CachedPolicy(bundle, [pack], DeployConfig(PRESETS["default"], calibrate=mode))
        policy.warm()
        outs[mode] = policy.infer(obs, episode_start=True)["rmuscle"]
        assert set(policy.engine.calibrations) == ({PRESETS["default"]} if mode == "on" else set())
        policy.close()
    on, off = outs["on"], outs["off"]
    assert on["hit"] and off["hit"]
    assert on["caches_off"] == ["context"] and off["caches_off"] == []
    S = on["rows_recomputed"][0]  # every prefix row (the prompt's padding trimmed)
    assert set(on["rows_recomputed"]) == {S} and S > on["visual_rows"]  # the context cache ran dense ...
    assert all(r < S for r in off["rows_recomputed"])
    assert on["neurons_used"] == off["neurons_used"] < [bundle.cfg.expert.mlp_dim] * bundle.cfg.expert.depth  # ... not the action cache


def test_calibration_is_on_in_bf16_by_default_only():
    cfg = DeployConfig()
    assert cfg.calibrating("bfloat16") and not cfg.calibrating("float32")
    assert DeployConfig(calibrate="on").calibrating("float32") and not DeployConfig(calibrate="off").calibrating("bfloat16")
    with pytest.raises(Exception, match="auto, on or off"):
        DeployConfig(calibrate="sometimes").calibrating("float32")


def _version_of(pack, tmp_path, version: int, name: str):
    """A copy of `pack` as version `version` of its task."""
    import shutil
    from pathlib import Path

    import zarr

    from runtime.pack import open_pack

    out = tmp_path / name
    shutil.copytree(Path(pack.url), out)
    zarr.open_group(str(out), mode="r+").attrs.update({"version": version})
    return open_pack(out)


def test_a_new_version_is_checked_when_swapped_in_and_a_failing_one_leaves_the_served_one(pack, bundle, tmp_path):
    """Issue 35: a learner's new version was first verified inside the robot call that routed to it after the swap,
    and one that failed took its task out of service. Now the engine checks it at the swap, on its thread."""
    from pathlib import Path

    from tests.builders.test_pack_faults import _rewrite

    registry = PackRegistry([pack])
    engine = Engine(bundle, DeployConfig(PRESETS["default"], t_avl_ms=1e9, verify="sample"), registry)
    broken = _version_of(pack, tmp_path, 2, "v2_broken.zarr")
    first = int(np.flatnonzero(broken.array("entries/initial"))[0])
    other = int(np.flatnonzero(broken.array("entries/episode") != broken.array("entries/episode")[first])[-1])
    _rewrite(Path(broken.url), "masks/indices", lambda a: _swapped(a, first, other))
    assert not registry.swap(broken)  # refused by serve's spot check
    assert registry.current(pack.task) is pack and broken.url in engine.out_of_service
    good = _version_of(pack, tmp_path, 3, "v3.zarr")
    assert registry.swap(good) and registry.current(pack.task) is good
    assert good.url in engine.stores  # its store was made by the check, before any call routed to it
    engine.close()


def _swapped(a, i, j):
    a = a.copy()
    a[[i, j]] = a[[j, i]]
    return a


def test_an_engine_without_a_thread_runs_calls_through_its_queue(pack, bundle):
    """Issue 35: one engine mode. Without a thread, a call is queued and run by `step`, as the serving thread runs
    it; calls go before queued jobs, and a call made inside a call runs at once."""
    engine = Engine(bundle, DeployConfig(PRESETS["default"], t_avl_ms=1e9), [pack])
    assert engine.jobs  # the initial entries' reconstructions wait in the queue
    queued = engine.submit(lambda: len(engine.jobs))
    assert not queued.done()  # nothing runs until the queue is stepped
    jobs = len(engine.jobs)
    assert engine.step() and queued.result(0) == jobs  # the call ran first, before any job
    assert engine.call(lambda: engine.call(lambda: 7)) == 7  # a call inside a call: at once, no deadlock
    assert engine.settle(None) and not engine.jobs
    policy = CachedPolicy(bundle, engine=engine)
    reply = policy.infer(_obs_of_entry(pack, 0), episode_start=True)
    assert reply["rmuscle"]["pack"] == pack.pack_id and reply["actions"].shape == (10, 14)
    engine.close()
