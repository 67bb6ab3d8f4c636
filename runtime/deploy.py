"""Deploy-time runtime (paper §4.2, §5): route → retrieve → cached call, with a sliding window of
reconstructed entries prepared in the background while the robot executes.

* `PackIndex`: one pack's retrieval keys (unit-norm flattened ViT features), joint histories
  and entry coordinates, loaded once.
* `CacheManager`: the window of ready entries. `set_window(ids)` retains what stays, releases
  what leaves and queues what enters; a worker reconstructs entries (dense prefill on compact
  inputs, then the masked-weight gather) one at a time, within the budget
  `N_prep = min{N_cand, ⌊M_free/M_entry⌋, ⌊(T_avl − T_trans)/T̄_rec⌋}`. A failed
  reconstruction marks the entry unusable; it never reaches a call.
* `CachedPolicy`: one robot's session. Each call computes the ViT up to the retrieval layer,
  retrieves among *ready* entries only (never waiting beyond `wait_ms`), falls back to dense
  for the rest of the episode when the best cosine is below the threshold, resets the window
  when the same reference repeats more than `max_calls` times (a stall), and runs the cached
  model. Without a pack for the prompt it runs dense and says so.

The model is shared: a lock serialises calls and reconstructions, and a waiting call makes
the worker pause after the entry in hand, so a call waits at most one reconstruction. Each job
runs in a thread of its own that ends with it (`in_passing_thread`): a long-lived second thread
running torch slows every call on a small CPU.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from runtime.caches import CachedPi05, ReferenceEntry, reconstruct_entry
from runtime.observation import Observation
from runtime.pack import Pack
from runtime.policy import Bundle, finish_actions, prepare_inputs
from runtime.errors import CacheEntryError
from runtime.ratios import Ratios
from runtime.retrieval import cosine_topk, normalise_rows, retrieve


def normalise_prompt(text: str) -> str:
    return " ".join(text.strip().lower().replace("_", " ").split())


@dataclass
class DeployConfig:
    ratios: Ratios | None = None  # one set for every pack; None: each pack's own (those it was built with)
    top_t: int = 4  # T: candidate episodes / retrieval candidates
    lookahead: int = 4  # L: positions ahead kept per candidate episode (window T(L+1))
    history_len: int = 4  # joint history length for the rerank
    fallback_cosine: float | None = None  # None: each pack's calibrated threshold (0.8 for packs without one)
    max_calls: int | None = None  # stall: same reference more often than this in a row (default: longest episode)
    wait_ms: float = 50.0  # the most a call waits for a reconstruction in flight
    memory_cap_bytes: int = 2 << 30  # M_free is this cap minus the window's bytes
    t_avl_ms: float = 1000.0  # time the robot executes a chunk (reconstruction interval)
    t_trans_ms: float = 0.0  # input transfer time (0 on CPU: compact inputs are already in host memory)
    dense: bool = False  # baseline: never use a pack
    use_context: bool = True  # Context Cache on hits (off: dense prefill; an ablation)
    use_action: bool = True  # Action Cache on hits (off: dense denoise; an ablation)
    pack_ratios: dict[str, Ratios] = field(default_factory=dict)  # per pack URL; before `ratios`
    ratios_source: str = "given"  # where `ratios`/`pack_ratios` came from, for the startup line and metadata

    def ratios_for(self, pack: Pack) -> tuple[Ratios, str]:
        """The ratios `pack` is served at and where they come from; refuses a ρn above the pack's own
        (its masks hold only that many neurons)."""
        ratios, source = self.pack_ratios.get(pack.url) or self.ratios, self.ratios_source
        if ratios is None:
            ratios, source = Ratios(*pack.ratios), "pack"
        own_p, own_n = pack.ratios
        if ratios.rho_n > own_n + 1e-9:
            raise CacheEntryError(f"rho_n {ratios.rho_n} ({source}) exceeds the {own_n} {pack.url} was built with "
                                  f"(its ratios: rho_p {own_p}, rho_n {own_n}); serve it at its own ratios (no --preset), "
                                  "choose a faster preset, or rebuild the pack")
        return ratios, source


class PackIndex:
    def __init__(self, pack: Pack, ratios: Ratios | None = None):
        self.pack = pack
        self.ratios = ratios or Ratios(*pack.ratios)  # what this pack is served at
        n = pack.num_entries
        self.keys = normalise_rows(pack.array("entries/features").reshape(n, -1))
        self.history = pack.array("entries/history")
        self.episode = pack.array("entries/episode")
        self.step = pack.array("entries/step")
        self.initial = pack.array("entries/initial")
        self.by_position = {(int(e), int(s)): i for i, (e, s) in enumerate(zip(self.episode, self.step))}
        self.max_calls = int(max(np.bincount(self.episode))) if n else 0
        self.instructions = {normalise_prompt(t) for t in pack.instructions}
        self.layout = pack.arm_layout
        self.fallback_cosine = pack.fallback_cosine

    @property
    def id(self) -> str:
        return self.pack.pack_id

    def position(self, episode: int, step: int) -> int | None:
        return self.by_position.get((int(episode), int(step)))


class CacheManager:
    """The window of reconstructed entries for one session, filled by a background worker."""

    def __init__(self, index: PackIndex, cached: CachedPi05, cfg: DeployConfig, background: bool = True):
        self.index, self.cached, self.cfg = index, cached, cfg
        self.lock = cached.lock  # the model's: calls and every session's reconstructions take turns
        self.ready: dict[int, ReferenceEntry] = {}
        self.pinned: set[int] = set()  # initial-state entries: kept for every episode's first call
        self.wanted: set[int] = set()
        self.failed: set[int] = set()
        self.queue: queue.Queue[tuple[str, int] | None] = queue.Queue()
        self.prepared: list[int] = []  # entries holding gathered expert weights, oldest first
        self.queued: set[int] = set()
        self.rec_ms: float | None = None  # T̄_rec, running mean
        self.entry_bytes: int | None = None  # M_entry, measured
        self.call_waiting = threading.Event()
        self.max_prepared = 2
        self.reconstructed = 0
        self.pending = 0  # jobs submitted and not yet finished
        self._cv = threading.Condition()
        self.worker = threading.Thread(target=self._work, daemon=True) if background else None
        if self.worker:
            self.worker.start()

    # -- budget --------------------------------------------------------------------------------
    def used_bytes(self) -> int:
        return sum(_entry_bytes(e) + _gathered_bytes(e) for e in self.ready.values())

    def budget(self, n_cand: int) -> int:
        """N_prep = min{N_cand, ⌊M_free/M_entry⌋, ⌊(T_avl − T_trans)/T̄_rec⌋}."""
        n = n_cand
        if self.entry_bytes:
            n = min(n, max(0, (self.cfg.memory_cap_bytes - self.used_bytes()) // self.entry_bytes))
        if self.rec_ms:
            n = min(n, max(0, int((self.cfg.t_avl_ms - self.cfg.t_trans_ms) // self.rec_ms)))
        return int(n)

    # -- window --------------------------------------------------------------------------------
    def set_window(self, ids: list[int]) -> dict:
        """Retain entries in `ids`, release the others (pinned ones stay), queue entering ones."""
        wanted = set(ids)
        with self._cv:
            released = [i for i in self.ready if i not in wanted and i not in self.pinned]
            for i in released:
                del self.ready[i]
                if i in self.prepared:
                    self.prepared.remove(i)
            self.wanted = wanted | self.pinned
            entering = [i for i in ids if i not in self.ready and i not in self.queued and i not in self.failed]
            n = self.budget(len(entering))
            for i in entering[:n]:
                self.queued.add(i)
                self._submit(("reconstruct", i))
        return {"retained": sorted(wanted & set(self.ready)), "released": sorted(released),
                "entering": entering[:n], "deferred": entering[n:]}

    def pin(self, ids: list[int]) -> None:
        with self._cv:
            self.pinned |= set(ids)
        self.set_window(sorted(self.wanted | set(ids)))

    def wait_all(self, ids: set[int], timeout_ms: float | None) -> bool:
        """Wait until every entry of `ids` is ready or failed (None: no time limit)."""
        deadline = None if timeout_ms is None else time.perf_counter() + timeout_ms / 1e3
        with self._cv:
            while ids - set(self.ready) - self.failed:
                if not (ids & self.queued):
                    break
                left = None if deadline is None else deadline - time.perf_counter()
                if left is not None and left <= 0:
                    break
                self._cv.wait(left)
            return not (ids - set(self.ready) - self.failed)

    def wait_ready(self, ids: set[int], timeout_ms: float) -> bool:
        deadline = time.perf_counter() + timeout_ms / 1e3
        with self._cv:
            while not (ids & set(self.ready)):
                left = deadline - time.perf_counter()
                if left <= 0 or not (ids & (self.queued | set(self.ready))):
                    return bool(ids & set(self.ready))
                self._cv.wait(left)
            return True

    def prefetch(self, ids: list[int]) -> None:
        """Gather the masked expert weights of the entries likely used next (in the background).

        Gathered weights are large (3·K·D floats per expert layer and group: ~100 MB per entry on
        `bench`), so only `max_prepared` entries hold them; the rest gather on demand."""
        for i in ids:
            if i is not None:
                self._submit(("gather", int(i)))

    def _submit(self, job: tuple[str, int]) -> None:
        with self._cv:
            self.pending += 1
        self.queue.put(job)

    def _done(self) -> None:
        with self._cv:
            self.pending -= 1
            self._cv.notify_all()

    def settle(self, timeout_ms: float | None) -> bool:
        """Wait until no job is queued or running (None: no time limit) → whether it settled.

        What the window gets done while the robot executes a chunk: an evaluation whose robot
        executes instantly calls this with the chunk's execution time."""
        if self.worker is None:
            self.drain()
        deadline = None if timeout_ms is None else time.perf_counter() + timeout_ms / 1e3
        with self._cv:
            while self.pending:
                left = None if deadline is None else deadline - time.perf_counter()
                if left is not None and left <= 0:
                    return False
                self._cv.wait(left)
            return True

    def drain(self) -> None:
        """Run everything queued, in the caller's thread (tests and no-worker mode)."""
        while not self.queue.empty():
            job = self.queue.get_nowait()
            if job is not None:
                try:
                    self._run(job)
                finally:
                    self._done()

    def close(self) -> None:
        if self.worker:
            self.queue.put(None)
            self.worker.join(30)

    def _work(self) -> None:
        while True:
            job = self.queue.get()
            if job is None:
                return
            while self.call_waiting.is_set():  # calls go first
                time.sleep(0.001)
            try:
                in_passing_thread(self._run, job)
            finally:
                self._done()

    def _run(self, job: tuple[str, int]) -> None:
        kind, i = job
        if kind == "reconstruct":
            self._reconstruct(i)
        else:
            self._gather(i)

    def _gather(self, i: int) -> None:
        entry = self.ready.get(i)
        if entry is None or i in self.prepared:
            return
        with self.lock:
            self.cached.prepare(entry, self.index.ratios.rho_n)
        self.note_prepared(i)

    def note_prepared(self, i: int) -> None:
        """Entry i now holds gathered weights (here or on a call): keep at most `max_prepared`."""
        with self._cv:
            if i in self.prepared:
                return
            self.prepared.append(i)
            while len(self.prepared) > self.max_prepared:
                old = self.ready.get(self.prepared.pop(0))
                if old is not None:
                    old._gathered.clear()

    def _reconstruct(self, i: int) -> None:
        if i not in self.wanted:  # left the window while queued
            with self._cv:
                self.queued.discard(i)
            return
        t = time.perf_counter()
        try:
            pack = self.index.pack
            compact, masks = pack.compact_inputs(i), pack.masks(i)  # storage reads: outside the model lock
            with self.lock:  # compute: a waiting call waits for at most this one entry
                entry = reconstruct_entry(self.cached.model, compact, masks, float(pack.attrs["rho_n"]), entry_id=i)
        except Exception:  # noqa: BLE001 - a bad entry must never reach a call; it is marked and skipped
            with self._cv:
                self.failed.add(i)
                self.queued.discard(i)
                self._cv.notify_all()
            return
        ms = 1e3 * (time.perf_counter() - t)
        with self._cv:
            self.rec_ms = ms if self.rec_ms is None else 0.8 * self.rec_ms + 0.2 * ms
            self.entry_bytes = _entry_bytes(entry)
            self.queued.discard(i)
            self.reconstructed += 1
            if i in self.wanted:
                self.ready[i] = entry
            self._cv.notify_all()

    def state(self) -> dict:
        return {"ready": len(self.ready), "queued": len(self.queued), "failed": len(self.failed),
                "prepared": len(self.prepared),
                "pinned": len(self.pinned), "window": len(self.wanted), "bytes": self.used_bytes(),
                "reconstruct_ms": self.rec_ms, "reconstructed": self.reconstructed}


def in_passing_thread(fn, *args) -> None:
    """Run fn(*args) in a thread that ends with it.

    A thread that has run torch ops keeps its OpenMP team until it exits. With a second team on the
    cores the calls use, libgomp stops its threads spinning between parallel regions, and each of a
    call's many small ops pays a wake-up: on 2 cores the cached `bench` denoise went from 225 to
    280 ms beside an idle worker, and back to 225 ms once the worker's thread had ended."""
    t = threading.Thread(target=fn, args=args, daemon=True, name="rmuscle-reconstruct")
    t.start()
    t.join()


def _entry_bytes(e: ReferenceEntry) -> int:
    """Reconstructed states and masks (what every window entry holds)."""
    return e.nbytes()


def _gathered_bytes(e: ReferenceEntry) -> int:
    """Gathered expert weights (held by at most `max_prepared` entries)."""
    return sum((w.gate.numel() + w.up.numel() + w.down.numel()) * w.gate.element_size() for w in e._gathered.values())


@dataclass
class Session:
    calls: int = 0
    fallback: str | None = None  # why this episode runs dense
    candidates: list[int] = field(default_factory=list)  # T candidate episodes
    states: list[np.ndarray] = field(default_factory=list)
    last_ref: int | None = None
    repeats: int = 0
    hits: int = 0
    stall_resets: int = 0


class PackRegistry:
    """The packs a server serves, one per task. `swap` puts in a newer version of a task's pack (or a
    first pack for a new task); sessions take it up when their next episode starts, so no episode
    changes packs midway and no connection drops. The learner swaps from its own thread."""

    def __init__(self, packs: list[Pack] = ()):
        self._lock = threading.Lock()
        self._by_task: dict[str, Pack] = {}
        self.generation = 0
        for p in packs:
            if p.task in self._by_task and self._by_task[p.task].version == p.version:
                continue  # the same task and version twice: the first given wins
            self.swap(p)

    def packs(self) -> list[Pack]:
        with self._lock:
            return list(self._by_task.values())

    def swap(self, pack: Pack) -> bool:
        """Serve `pack` for its task if it is newer than the one served → whether it was put in."""
        with self._lock:
            current = self._by_task.get(pack.task)
            if current is not None and current.version >= pack.version:
                return False
            self._by_task[pack.task] = pack
            self.generation += 1
            return True

    def current(self, task: str) -> Pack | None:
        with self._lock:
            return self._by_task.get(task)

    def for_instruction(self, text: str) -> Pack | None:
        """The pack that serves this instruction, if any (as sessions route prompts)."""
        p = normalise_prompt(text)
        return next((pack for pack in self.packs() if p in {normalise_prompt(t) for t in pack.instructions}), None)


class CachedPolicy:
    """rMuscle's deploy-time policy: `infer(obs)` → actions + timing + per-call statistics.

    `packs` is a list, or a `PackRegistry` whose newer versions the session takes up at each
    episode start."""

    name = "rmuscle"

    def __init__(self, bundle: Bundle, packs: list[Pack] | PackRegistry, cfg: DeployConfig, seed: int = 0,
                 background: bool = True, cached: CachedPi05 | None = None):
        self.bundle, self.cfg, self.seed, self.background = bundle, cfg, seed, background
        self.cached = cached or CachedPi05(bundle.model)
        self.lock = self.cached.lock  # sessions over one model share its lock
        self.registry = packs if isinstance(packs, PackRegistry) else None
        self.indexes, self.managers = [], {}
        self._load(self.registry.packs() if self.registry else list(packs))
        self.totals = {"calls": 0, "hits": 0, "fallbacks": 0, "no_pack": 0, "stall_resets": 0}
        self.reset()

    def _load(self, packs: list[Pack]) -> None:
        """Index `packs` and start their windows (closing those of packs no longer served)."""
        self._generation = self.registry.generation if self.registry else 0
        keep = {p.url for p in packs}
        for url in [u for u in self.managers if u not in keep]:
            self.managers.pop(url).close()
        self.indexes = [next((ix for ix in self.indexes if ix.pack.url == p.url), None) or PackIndex(p, self.cfg.ratios_for(p)[0])
                        for p in packs]
        for ix in self.indexes:
            if ix.pack.url not in self.managers:  # initial-position entries, ready before an episode starts
                self.managers[ix.pack.url] = CacheManager(ix, self.cached, self.cfg, self.background)
                self.managers[ix.pack.url].pin([int(i) for i in np.flatnonzero(ix.initial)])

    def warm(self, timeout_s: float | None = None) -> bool:
        """Block until every pack's initial-state entries are reconstructed (before episodes start)."""
        for m in self.managers.values():
            if m.worker is None:
                m.drain()
        return all(m.wait_all(set(m.pinned), None if timeout_s is None else 1e3 * timeout_s)
                   for m in self.managers.values())

    def reset(self) -> None:
        if self.registry is not None and self.registry.generation != self._generation:
            self._load(self.registry.packs())  # a newer pack version, between episodes
        self.session = Session()
        self._gen = torch.Generator().manual_seed(self.seed)
        for m in self.managers.values():
            m.set_window(sorted(m.pinned))

    def close(self) -> None:
        for m in self.managers.values():
            m.close()

    def settle(self, timeout_ms: float | None = None) -> bool:
        """Let the background work queued by the last call finish, for at most `timeout_ms`
        (None: the chunk's execution time, `t_avl_ms`): the robot executing the chunk."""
        bound = self.cfg.t_avl_ms if timeout_ms is None else timeout_ms
        return all([m.settle(bound) for m in self.managers.values()])

    def route(self, prompt: str) -> PackIndex | None:
        p = normalise_prompt(prompt)
        return next((ix for ix in self.indexes if p in ix.instructions), None)

    def infer(self, obs: Observation, episode_start: bool = False) -> dict:
        if episode_start:
            self.reset()
        t0 = time.perf_counter()
        s, cfg, model = self.session, self.bundle.cfg, self.bundle.model
        inputs = prepare_inputs(self.bundle, [obs])
        noise = torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=self._gen)
        index = None if self.cfg.dense else self.route(obs.prompt)
        stats: dict = {"pack": index.id if index else None, "reference": None, "cosine": None, "fallback": None,
                       "ratios": {"rho_p": index.ratios.rho_p, "rho_n": index.ratios.rho_n} if index else None}
        if index is None:
            stats["fallback"] = "dense baseline" if self.cfg.dense else "no pack serves this instruction"
            self.totals["no_pack"] += not self.cfg.dense
        s.states = (s.states + [obs.state.astype(np.float32)])[-self.cfg.history_len:]
        history = np.stack([s.states[0]] * (self.cfg.history_len - len(s.states)) + s.states)
        manager = self.managers[index.pack.url] if index else None
        manage_ms = retrieval_ms = 0.0
        entry = None
        self._waiting(True)
        try:
            with self.lock:
                self._waiting(False)
                with torch.inference_mode():
                    t1 = time.perf_counter()
                    feats = [model.vision.features(img, cfg.feature_layer) for img in inputs.images]
                    t_vit = time.perf_counter()
                if manager is not None and s.fallback is None:
                    tr = time.perf_counter()
                    match = self._retrieve(index, manager, feats, history)
                    retrieval_ms = 1e3 * (time.perf_counter() - tr)
                    if match is not None:
                        stats.update(reference=match.index, cosine=match.cosine, joint_distance=match.joint_distance,
                                     episode=int(index.episode[match.index]), step=int(index.step[match.index]))
                        threshold = index.fallback_cosine if self.cfg.fallback_cosine is None else self.cfg.fallback_cosine
                        if match.cosine < threshold:
                            s.fallback = f"best cosine {match.cosine:.3f} < {threshold:.3f}"
                            self.totals["fallbacks"] += 1
                        else:
                            entry = manager.ready.get(match.index)
                    elif s.calls == 0:
                        stats["fallback"] = "no initial entry ready yet"
                stats["fallback"] = stats["fallback"] or s.fallback
                actions, st = self.cached.run(inputs.as_args(), entry, index.ratios if index else None, noise,
                                              self.cfg.use_context, self.cfg.use_action, features=feats)
            if entry is not None:
                s.hits += 1
                self.totals["hits"] += 1
                manager.note_prepared(int(stats["reference"]))
            if manager is not None and s.fallback is None and stats["reference"] is not None:
                tm = time.perf_counter()
                ref = int(stats["reference"])
                stats["window"] = self._slide(index, manager, ref)
                manager.prefetch([index.position(int(index.episode[ref]), int(index.step[ref]) + 1), ref])
                manage_ms = 1e3 * (time.perf_counter() - tm)
        finally:
            self._waiting(False)
        s.calls += 1
        self.totals["calls"] += 1
        total = 1e3 * (time.perf_counter() - t0)
        stats.update(hit=entry is not None, rows_recomputed=st.rows_recomputed, visual_rows=st.visual_rows,
                     neurons_used=[min(d.values(), default=0) for d in st.neurons_used],  # per layer, masked steps
                     retrieval_ms=retrieval_ms, manage_ms=manage_ms, gather_ms=st.gather_ms, stall_resets=s.stall_resets,
                     cache=manager.state() if manager else None)
        timing = {"vit_ms": 1e3 * (t_vit - t1), "prefill_ms": st.prefill_ms, "denoise_ms": st.denoise_ms,
                  "infer_ms": total}
        return {"actions": finish_actions(self.bundle, actions)[0], "policy_timing": timing, "rmuscle": stats}

    # -- internals -------------------------------------------------------------------------------
    def _waiting(self, on: bool) -> None:
        """Tell this session's background workers that a call wants the model lock."""
        for m in self.managers.values():
            m.call_waiting.set() if on else m.call_waiting.clear()

    def _retrieve(self, index: PackIndex, manager: CacheManager, feats, history):
        s = self.session
        query = torch.cat([f.flatten(1) for f in feats], dim=1)[0].numpy()
        if s.calls == 0:
            initial = set(int(i) for i in np.flatnonzero(index.initial))
            manager.wait_all(initial, self.cfg.wait_ms)  # normally ready long before (see warm)
            if not initial & set(manager.ready):
                return None
            allowed = np.zeros(len(index.keys), bool)
            allowed[list(initial & set(manager.ready))] = True
            top, _ = cosine_topk(query, index.keys, self.cfg.top_t, allowed)  # candidate episodes: the T most similar starts
            s.candidates = [int(index.episode[i]) for i in top]
        else:
            ready = [i for i in manager.ready if int(index.episode[i]) in s.candidates] or list(manager.ready)
            if not ready and not manager.wait_ready(manager.wanted, self.cfg.wait_ms):
                return None
            allowed = np.zeros(len(index.keys), bool)
            allowed[ready or list(manager.ready)] = True
        match = retrieve(query, history, index.keys, index.history, self.cfg.top_t, allowed, index.layout)
        if match is None:
            return None
        s.repeats = s.repeats + 1 if match.index == s.last_ref else 1
        s.last_ref = match.index
        limit = self.cfg.max_calls or index.max_calls
        if s.repeats > limit:  # stalled: the robot keeps seeing the same reference
            s.stall_resets += 1
            self.totals["stall_resets"] += 1
            s.repeats, s.last_ref = 0, None
            manager.set_window(sorted(manager.pinned))
        return match

    def _slide(self, index: PackIndex, manager: CacheManager, ref: int) -> dict:
        """Window: for each candidate episode, its position aligned with the match and the next L."""
        s = self.session
        step = int(index.step[ref])
        ids = []
        for e in s.candidates or [int(index.episode[ref])]:
            for d in range(self.cfg.lookahead + 1):
                i = index.position(e, step + d)
                if i is not None:
                    ids.append(i)
        return manager.set_window(ids)

    def health(self) -> dict:
        t = self.totals
        return {"packs": [ix.id for ix in self.indexes], "calls": t["calls"],
                "hit_rate": t["hits"] / t["calls"] if t["calls"] else None, "fallbacks": t["fallbacks"],
                "no_pack_calls": t["no_pack"], "stall_resets": t["stall_resets"],
                "window": {m.index.id: m.state() for m in self.managers.values()}}
