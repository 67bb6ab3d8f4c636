"""Pack sizes and speeds: chunking/compression choices, build time per entry on the `bench`
config, and `inspect` on an 800-entry pack.

The chunking study writes the ViT-feature array (the pack's bulk: [N, 3, 256, 1152] fp16 on
`bench`/`pi05`) under several layouts and measures bytes per entry, the time to load every
entry's features (scaled to 800 entries) and the time to read one entry.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from profiling.timing import machine
from runtime.arrays import to_numpy
from runtime import pack_schema as col


def _bench_features(n: int) -> np.ndarray:
    """Real SigLIP features of the bench model on workstation images, varied per entry."""
    import torch

    from builders.workstation import StationConfig, Workstation
    from runtime.pi05.config import from_name
    from runtime.pi05.model import Pi05

    cfg = from_name("bench")
    model = Pi05.from_config(cfg, seed=0)
    st = Workstation(StationConfig(task="bottle_to_pad", image_size=224))
    base = []
    with torch.inference_mode():
        for seed in range(4):
            obs = st.reset(seed, seed % 4)
            imgs = torch.stack([torch.from_numpy(obs["images"][c]) for c in st.config.cameras]).permute(0, 3, 1, 2)
            base.append(to_numpy(model.vision.features(imgs.float() / 127.5 - 1, cfg.feature_layer)))
    rng = np.random.default_rng(0)
    return np.stack([base[i % 4] + rng.normal(0, 0.02, base[0].shape) for i in range(n)]).astype(np.float16)


def chunking_study(n: int) -> dict:
    import zarr
    from zarr.codecs import Crc32cCodec, ZstdCodec

    feats = _bench_features(n)
    shape = feats.shape
    layouts = {
        "entry chunks, shards of 64, zstd-3 + crc32c (chosen)": dict(chunks=(1, *shape[1:]), shards=(min(64, n), *shape[1:]),
                                                                     compressors=[ZstdCodec(level=3), Crc32cCodec()]),
        "entry chunks, no shards, zstd-3 + crc32c": dict(chunks=(1, *shape[1:]), compressors=[ZstdCodec(level=3), Crc32cCodec()]),
        "entry chunks, shards of 64, crc32c only": dict(chunks=(1, *shape[1:]), shards=(min(64, n), *shape[1:]),
                                                        compressors=[Crc32cCodec()]),
        "16-entry chunks, zstd-3 + crc32c": dict(chunks=(16, *shape[1:]), compressors=[ZstdCodec(level=3), Crc32cCodec()]),
    }
    out = {}
    for name, kw in layouts.items():
        d = Path(tempfile.mkdtemp(prefix="rmuscle-chunks-"))
        try:
            arr = zarr.open_group(str(d), mode="w").create_array("f", shape=shape, dtype="float16", **kw)
            arr[...] = feats
            files = [p for p in d.rglob("*") if p.is_file()]
            size = sum(p.stat().st_size for p in files)
            a = zarr.open_group(str(d), mode="r")["f"]
            t = time.perf_counter()
            a[...]
            load = time.perf_counter() - t
            t = time.perf_counter()
            for i in range(0, n, max(1, n // 8)):
                a[i]
            one = (time.perf_counter() - t) / len(range(0, n, max(1, n // 8)))
            out[name] = {"bytes_per_entry": size / n, "objects": len(files), "load_800_s": load / n * 800,
                         "read_one_ms": 1e3 * one}
        finally:
            shutil.rmtree(d, ignore_errors=True)
    return out


BENCH_CAMERAS = ("cam_high", "cam_front", "cam_wrist")


def bench_bundle(config: str = "bench", dtype: str = "float32"):
    """The `bench` config (or X-VLA's `xvla_bench`) with seeded random weights, seeing the workstation's
    three cameras (X-VLA: with the workstation's BART-layout tokenizer), run in `dtype`."""
    from runtime.policy import with_precision

    return with_precision(_random_bench_bundle(config), dtype)


def _random_bench_bundle(config: str):
    from runtime.family import family_of_config_name

    return family_of_config_name(config).random_bundle(config, BENCH_CAMERAS, 14)


def record_bench_episodes(root: Path, calls_per_episode: int, episodes: int = 1, seed: int = 0) -> Path:
    from builders.record import RecordSettings, record

    n_action = max(1, 40 // calls_per_episode)  # the closed-loop expert's bottle_to_pad episodes take ~40 steps
    record(root, RecordSettings(task="bottle_to_pad", episodes_per_region=episodes, regions=1, image_size=224,
                                cameras=BENCH_CAMERAS, n_action_steps=n_action, seed=seed))
    return root


def record_replay_episodes(root: Path, calls_per_episode: int, held_out: int = 1):
    """Two reference episodes (for the pack) and `held_out` others (other seeds, same region),
    recorded apart so that no replayed call is in the pack → (reference dataset, [[Observation]])."""
    from builders.episodes import load_calls
    from runtime.observation import Observation

    refs = record_bench_episodes(root / "refs", calls_per_episode, episodes=2, seed=0)
    record_bench_episodes(root / "held", calls_per_episode, episodes=held_out, seed=1)
    calls = load_calls(root / "held").calls
    episodes = [[Observation(c.images, c.state, c.task) for c in calls if c.episode == e]
                for e in sorted({c.episode for c in calls})]
    return refs, episodes


def bench_replay_setup(root: Path, calls_per_episode: int, preset: str = "default", held_out: int = 1,
                       config: str = "bench", dtype: str = "float32"):
    """`bench` (or `config`'s) bundle, a pack built in float32 from two recorded 224² expert episodes, and
    the calls of `held_out` other episodes → (bundle run in `dtype`, pack, [[Observation]])."""
    from builders.build_pack import build_pack
    from runtime.pack import open_pack
    from runtime.policy import with_precision

    bundle = bench_bundle(config)
    refs, episodes = record_replay_episodes(root, calls_per_episode, held_out)
    build_pack(refs, str(root / "pack.zarr"), bundle, preset=preset)
    return with_precision(bundle, dtype), open_pack(root / "pack.zarr"), episodes


def build_on_bench(entries: int, dtype: str = "float32") -> dict:
    from builders.build_pack import build_pack

    bundle = bench_bundle(dtype=dtype)
    d = Path(tempfile.mkdtemp(prefix="rmuscle-packbench-"))
    try:
        record_bench_episodes(d / "eps", entries)
        t = time.perf_counter()
        bundle.fingerprint()  # hashing the weights is once per model, not per entry
        fp_s = time.perf_counter() - t
        t = time.perf_counter()
        s = build_pack(d / "eps", str(d / "pack.zarr"), bundle)
        secs = time.perf_counter() - t
        return {"entries": s.entries, "build_s_per_entry": secs / s.entries, "bytes_per_entry": s.bytes / s.entries,
                "fingerprint_s": fp_s}
    finally:
        shutil.rmtree(d, ignore_errors=True)


def inspect_800() -> dict:
    """An 800-entry pack (tiny sizes; inspect reads attributes and small columns only)."""
    from builders import pack_writer
    from runtime.pi05.config import from_name
    from runtime.pi05.family import FAMILY

    SCHEMA = FAMILY.pack_schema  # the bench config's family

    cfg = from_name("tiny")
    n = 800
    sizes = {"cameras": 2, "tokens_per_image": 16, "vision_width": 32, "prompt_len": 48, "state_dim": 14,
             "history_len": 4, "expert_layers": 2, "groups": 2, "mask_k": 32, "N": n}
    rng = np.random.default_rng(0)
    arrays = {}
    for name, (dtype, dims) in SCHEMA.items():
        shape = tuple(sizes[d] for d in dims)
        arrays[name] = (rng.integers(0, 4, shape) if dtype.startswith("int") else rng.random(shape) > 0.5
                        if dtype == "bool" else rng.normal(size=shape)).astype(dtype)
    d = Path(tempfile.mkdtemp(prefix="rmuscle-inspect-"))
    try:
        url = str(d / "p800.zarr")
        manifest = pack_writer.write_arrays(url, arrays)
        pack_writer.finish(url, {"task": "bottle_to_pad", "instructions": ["move the bottle to the pad"],
                                 "model_fingerprint": "synthetic", "model_config": cfg.to_dict(), "feature_layer": 1,
                                 "rho_p": 0.4, "rho_n": 0.5, "groups": [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9]],
                                 "anchors": [0, 5], "cameras": ["cam_high", "cam_wrist"], "num_entries": n,
                                 "num_episodes": 4, "regions": [0, 1, 2, 3], "sizes": {k: v for k, v in sizes.items() if k != "N"},
                                 "tool_version": "bench", "created": "now", "manifest": manifest,
                                 "stored_bytes": pack_writer.stored_bytes(url), "mask_order": "rank"})
        t = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "rmuscle_cli.main", "inspect", url, "--json"], capture_output=True, text=True)
        wall = time.perf_counter() - t
        assert r.returncode == 0, r.stderr
        from runtime.pack import open_pack, pack_summary

        t = time.perf_counter()
        pack_summary(open_pack(url))
        inproc = time.perf_counter() - t
        return {"inspect_s_800": wall, "inspect_in_process_s_800": inproc}
    finally:
        shutil.rmtree(d, ignore_errors=True)


def serve_check(n: int = 800) -> dict:
    """What serve's start-up verification of an `n`-entry `bench`-sized pack costs (synthetic values in
    range): serve's start before it (the retrieval index read from the pack) against after it (every
    array read once, chunk counts, checksums and value ranges, then the index from those arrays),
    alternating, median of 3."""
    from builders import pack_writer
    from runtime.pi05.config import from_name
    from runtime.deploy import PackIndex
    from runtime.pack import open_pack
    from runtime.pi05.family import FAMILY

    SCHEMA = FAMILY.pack_schema
    from runtime.ratios import top_count

    cfg = from_name("bench")
    k = top_count(0.75, cfg.expert.mlp_dim)
    sizes = {"cameras": 3, "tokens_per_image": cfg.vision.tokens_per_image, "vision_width": cfg.vision.width,
             "prompt_len": cfg.tokenizer_max_length, "state_dim": 14, "history_len": 4, "expert_layers": cfg.expert.depth,
             "groups": 2, "mask_k": k, "N": n}
    rng = np.random.default_rng(0)
    arrays = {}
    for name, (dtype, dims) in SCHEMA.items():
        shape = tuple(sizes[d] for d in dims)
        if name == col.MASKS:  # each neuron once per mask, as a ranked mask holds it
            a = np.argsort(rng.random((*shape[:-1], cfg.expert.mlp_dim)), axis=-1)[..., : shape[-1]]
        elif dtype.startswith("int"):
            a = rng.integers(0, 4, shape)
        elif dtype == "bool":
            a = rng.random(shape) > 0.5
        else:
            a = rng.normal(size=shape)
        arrays[name] = a.astype(dtype)
    arrays[col.EPISODE] = (np.arange(n) // 40).astype(np.int32)
    arrays[col.STEP] = (np.arange(n) % 40).astype(np.int32)
    arrays[col.INITIAL] = arrays[col.STEP] == 0
    arrays[col.NOISE_SEED] = (arrays[col.EPISODE].astype(np.int64) * 1_000 + arrays[col.STEP])
    arrays[col.HISTORY][:, -1] = arrays[col.STATE]  # a history ends in its entry's state
    d = Path(tempfile.mkdtemp(prefix="rmuscle-servecheck-"))
    try:
        url = str(d / "p.zarr")
        manifest = pack_writer.write_arrays(url, arrays)
        del arrays
        pack_writer.finish(url, {"task": "bottle_to_pad", "instructions": ["move the bottle to the pad"],
                                 "model_fingerprint": "synthetic", "model_config": cfg.to_dict(),
                                 "feature_layer": cfg.feature_layer, "rho_p": 0.6, "rho_n": 0.75,
                                 "groups": [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9]], "anchors": [0, 5],
                                 "cameras": ["cam_high", "cam_front", "cam_wrist"], "num_entries": n,
                                 "num_episodes": n // 40, "regions": [0, 1, 2, 3],
                                 "sizes": {k_: v for k_, v in sizes.items() if k_ != "N"}, "tool_version": "bench",
                                 "created": "now", "manifest": manifest, "stored_bytes": pack_writer.stored_bytes(url)})
        PackIndex(open_pack(url))  # untimed: the first read pays lazy imports and a cold page cache
        before, after = [], []
        for _ in range(3):
            t = time.perf_counter()
            PackIndex(open_pack(url))
            before.append(time.perf_counter() - t)
            t = time.perf_counter()
            pack = open_pack(url)
            problems, read = pack.verify_for_serving()
            assert problems == [], problems
            PackIndex(pack, arrays=read)
            after.append(time.perf_counter() - t)
            del read
        b, a = float(np.median(before)), float(np.median(after))
        return {"serve_check_entries": n, "serve_start_before_s": b, "serve_start_after_s": a,
                "serve_check_s": a - b, "serve_check_pack_bytes": pack_writer.stored_bytes(url)}
    finally:
        shutil.rmtree(d, ignore_errors=True)


def run(quick: bool = False, dtype: str = "float32") -> dict:
    from runtime.pi05.config import from_name
    from runtime.pi05.config import entry_nbytes

    chunks = chunking_study(32 if quick else 128)
    build = build_on_bench(4 if quick else 8, dtype)
    insp = inspect_800()
    check = serve_check(100 if quick else 800)
    out = {**check, "bytes_per_entry": build["bytes_per_entry"], "inspect_s_800": insp["inspect_s_800"],
           "build_s_per_entry": build["build_s_per_entry"], "build_entries": build["entries"],
           "fingerprint_s": build["fingerprint_s"],
           "inspect_in_process_s_800": insp["inspect_in_process_s_800"], "chunking": chunks, "machine": machine()}
    for name in ("bench", "pi05"):
        cfg = from_name(name)
        out[f"{name}_compact_bytes_per_entry_est"] = 2 * cfg.num_cameras * cfg.vision.tokens_per_image * cfg.vision.width
        out[f"{name}_reconstructed_bytes_per_entry_bf16"] = entry_nbytes(cfg, 2)
    out["bytes_800_entries"] = 800 * out["bytes_per_entry"]
    return out


def table(r: dict) -> list[tuple[str, str, str]]:
    rows = [("pack bytes per entry (bench)", f"{r['bytes_per_entry'] / 1e6:.2f} MB", f"800: {r['bytes_800_entries'] / 1e9:.2f} GB"),
            ("build s per entry (bench)", f"{r['build_s_per_entry']:.2f}", f"{r['build_entries']} entries"),
            ("inspect on 800 entries (CLI, s)", f"{r['inspect_s_800']:.2f}", f"in-process {r['inspect_in_process_s_800']:.3f}"),
            (f"serve's start-up check, {r['serve_check_entries']} entries", f"{r['serve_check_s']:.2f} s",
             f"start {r['serve_start_before_s']:.2f} → {r['serve_start_after_s']:.2f} s")]
    for name, c in r["chunking"].items():
        rows.append((name, f"{c['bytes_per_entry'] / 1e6:.2f} MB/entry, {c['objects']} objects",
                     f"load 800: {c['load_800_s']:.2f} s, one: {c['read_one_ms']:.1f} ms"))
    return rows
