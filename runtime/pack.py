"""Task packs (zarr v3): the format's constants, the reader, and integrity checks.

The layout is documented in docs/pack_format.md. A pack is valid only when its root group
carries `format == "rmuscle-pack"`, a known `format_version` and a manifest with a content
checksum and chunk count for every array; the writer puts those attributes in last, so a
partial write never reads as a pack. The reader checks format, version and schema on open;
`verify()` recomputes every checksum (a missing zarr chunk silently reads as fill values, so
only the manifest can catch it).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from runtime.errors import BadInputError, CheckFailedError
from runtime import pack_schema as col

FORMAT = "rmuscle-pack"
FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)

# packs older than the `model_family` attribute are π0.5's (the registry's first family)
LEGACY_FAMILY = "pi05"

_POS_INT = {"type": "integer", "minimum": 1}
_RATIO = {"type": "number", "exclusiveMinimum": 0, "maximum": 1}


def entry_noise_seed(episode_seed: int, call: int) -> int:
    """The flow noise an entry's reference ran with: its episode's seed and its call (step), so every entry of an
    episode has one `noise_seed - step` (checked at load)."""
    return (episode_seed * 1_000 + call) % (2**62)


# The least mean overlap of an entry's stored masks with those the model rebuilds from its stored inputs
# (serve's spot check, validate's --min-consistency default).
MIN_MASK_OVERLAP = 0.98

TASK_NAME = r"^[A-Za-z0-9_][A-Za-z0-9_-]{0,127}$"  # a task name: letters, digits, _ and -; no separator, no dot


def safe_task_name(name: str) -> bool:
    import re

    return re.fullmatch(TASK_NAME, name) is not None


def attrs_schema(family: str = LEGACY_FAMILY) -> dict:
    """The root attributes a reader relies on (docs/pack_format.md), checked once in `open_pack`."""
    from runtime.family import family_named, names

    spec = family_named(family)
    sizes = spec.pack_sizes
    return {
        "type": "object",
        "required": ["task", "instructions", "num_entries", "num_episodes", "model_fingerprint", "model_config",
                     "rho_p", "rho_n", "groups", "cameras", "regions", "sizes", "manifest"]
                    + list(spec.pack_attrs),
        "properties": {
            # part of file names (`--pack-dir`'s `<task>.v<N>.zarr`): a name, never a path
            "task": {"type": "string", "pattern": TASK_NAME},
            "instructions": {"type": "array", "minItems": 1, "items": {"type": "string", "minLength": 1}},
            "num_entries": _POS_INT, "num_episodes": _POS_INT, "version": _POS_INT,
            "model_family": {"enum": list(names())},
            "model_fingerprint": {"type": "string", "minLength": 1},
            "model_config": {"type": "object"},
            "feature_layer": {"type": "integer", "minimum": 0},
            "rho_p": _RATIO, "rho_n": _RATIO,
            "groups": {"type": "array", "minItems": 1,
                       "items": {"type": "array", "minItems": 1, "items": {"type": "integer", "minimum": 0}}},
            "cameras": {"type": "array", "minItems": 1, "items": {"type": "string", "minLength": 1}},
            "regions": {"type": "array", "items": {"type": "integer", "minimum": 0}},
            "sizes": {"type": "object", "required": list(sizes), "properties": {k: _POS_INT for k in sizes}},
            "manifest": {"type": "object", "required": list(spec.pack_schema), "additionalProperties": {
                "type": "object", "required": ["sha256", "chunks"],
                "properties": {"sha256": {"type": "string", "pattern": "^[0-9a-f]{64}$"},
                               "chunks": {"type": "integer", "minimum": 0}}}},
            "retrieval": {"type": ["object", "null"],
                          # calibrated on the pack's own episodes and capped at the paper's 0.8; at 0 or below every
                          # scene, noise included, would count as a match
                          "properties": {"fallback_cosine": {"type": "number", "exclusiveMinimum": 0, "maximum": 0.8}}},
            "arm_layout": {"type": ["object", "null"]},
            "stored_bytes": {"type": "integer", "minimum": 0},
            "precision": {"enum": ["float32", "bfloat16"]},
            "parent": {"type": ["string", "null"]},
        },
    }


MAX_POSITION = 1 << 24  # episode ids, steps and frames beyond this are a writer's bug, not a recording


class PackError(BadInputError):
    """The pack cannot be read as an rMuscle pack (exit 2)."""


class PackCorrupt(CheckFailedError):
    """The pack reads, but an integrity check failed (exit 1)."""


class FingerprintMismatch(CheckFailedError):
    """The pack was built for another model."""


class FamilyMismatch(FingerprintMismatch):
    """The pack was built for another model family (π0.5 vs X-VLA)."""


def content_hash(a: np.ndarray) -> str:
    h = hashlib.sha256()
    h.update(str(a.dtype).encode())
    h.update(str(a.shape).encode())
    h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def open_store(url: str, mode: str = "r", storage_options: dict | None = None):
    """A zarr store for a local path or an fsspec URL (s3://…, memory://…)."""
    from zarr.storage import FsspecStore, LocalStore

    url = str(url)
    if "://" in url and not url.startswith("file://"):
        return FsspecStore.from_url(url, storage_options=storage_options, read_only=(mode == "r"))
    return LocalStore(url.removeprefix("file://"), read_only=(mode == "r"))


@dataclass
class Pack:
    url: str
    group: Any  # zarr.Group
    attrs: dict

    # -- attributes --------------------------------------------------------------------------
    @property
    def num_entries(self) -> int:
        return int(self.attrs["num_entries"])

    @property
    def task(self) -> str:
        return self.attrs["task"]

    @property
    def instructions(self) -> list[str]:
        return list(self.attrs["instructions"])

    @property
    def version(self) -> int:
        return int(self.attrs.get("version", 1))

    @property
    def pack_id(self) -> str:
        """Name and version, as the server and `inspect` show a pack (never a filesystem path)."""
        return f"{self.task}@v{self.version}"

    def content_digest(self) -> str:
        """One hash of every array's content (the manifest's checksums): two builds of the same inputs agree,
        wherever they ran; attributes that say when or where (timestamps, paths) do not enter it."""
        manifest = self.attrs["manifest"]
        return hashlib.sha256(json.dumps({k: manifest[k]["sha256"] for k in sorted(manifest)}).encode()).hexdigest()

    @property
    def precision(self) -> str:
        """The precision its entries (features, masks) were computed in; packs older than the attribute: float32."""
        return str(self.attrs.get("precision", "float32"))

    @property
    def model_fingerprint(self) -> str:
        return self.attrs["model_fingerprint"]

    @property
    def family(self) -> str:
        """The model family it was built for (`model_family`; packs older than the attribute: π0.5)."""
        return str(self.attrs.get("model_family", LEGACY_FAMILY))

    @property
    def family_spec(self):
        """That family (runtime.family.Family): its schema and what its entries are."""
        from runtime.family import family_named

        return family_named(self.family)

    @property
    def schema(self) -> dict[str, tuple[str, tuple[str, ...]]]:
        return self.family_spec.pack_schema

    @property
    def ratios(self) -> tuple[float, float]:
        return float(self.attrs["rho_p"]), float(self.attrs["rho_n"])

    @property
    def fallback_cosine(self) -> float:
        """The pack's calibrated retrieval threshold (`retrieval` attrs); the paper's 0.8 for packs without one."""
        from runtime.retrieval import PAPER_FALLBACK_COSINE

        return float((self.attrs.get("retrieval") or {}).get("fallback_cosine", PAPER_FALLBACK_COSINE))

    @property
    def history_len(self) -> int:
        return int(self.attrs["sizes"]["history_len"])

    @property
    def arm_layout(self):
        """Which state columns are each arm's joints and grippers, and the arms the task moves (packs
        built before the attribute existed: the default for their state size)."""
        from runtime.retrieval import ArmLayout

        d = self.attrs.get("arm_layout")
        return ArmLayout.from_dict(d) if d else ArmLayout.default_for(int(self.attrs["sizes"]["state_dim"]))

    def array(self, name: str) -> np.ndarray:
        return self.group[name][...]

    def entry(self, i: int) -> dict[str, np.ndarray]:
        """Everything stored for entry i (one chunk read per array)."""
        if not 0 <= i < self.num_entries:
            raise PackError(f"entry {i} outside 0..{self.num_entries - 1} in {self.url}")
        return {name.split("/", 1)[1] if name.startswith("entries/") else name: self.group[name][i] for name in self.schema}

    def compact_inputs(self, i: int):
        """Entry i's compact inputs as tensors (what reconstruction needs): π0.5's `CompactInputs`, X-VLA's
        `XVLACompact` (its reference noise drawn again from the entry's seed); a damaged value raises `PackCorrupt`."""
        return self.family_spec.pack_compact(self, i, self.entry(i))

    @property
    def model_config(self):
        """The config the pack was built for: a `Pi05Config` or an `XVLAConfig`."""
        return self.family_spec.config_from_dict(self.attrs["model_config"])

    def masks(self, i: int) -> list:
        """Entry i's ranked masks: [expert layer][group] int64 tensors (indices outside the expert's neurons
        are a damaged pack: `PackCorrupt`). π0.5 packs only: X-VLA's replay rebuilds its masks."""
        return self.family_spec.pack_masks(self, i)

    def reconstruct(self, model, i: int):
        """Entry i expanded into a full reference entry: a dense prefill on its compact inputs (π0.5), a
        dense replay of its denoising loop (X-VLA)."""
        return self.family_spec.reconstruct(self, model, i)

    def entry_nbytes(self, bytes_per_value: int = 4) -> int:
        """M_entry: one reconstructed entry's bytes at this pack's ρn, in a precision of `bytes_per_value`."""
        return self.family_spec.entry_nbytes(self, bytes_per_value)

    def nbytes_stored(self) -> int:
        return int(self.attrs.get("stored_bytes", 0))

    # -- integrity -----------------------------------------------------------------------------
    def verify(self) -> list[str]:
        """Recompute every array's checksum and chunk count against the manifest → problems."""
        problems = []
        manifest = self.attrs["manifest"]
        for name in self.schema:
            entry = manifest.get(name)
            if entry is None:
                problems.append(f"{name}: not in the manifest")
                continue
            try:
                arr = self.group[name]
                data = arr[...]
            except KeyError:
                problems.append(f"{name}: array is missing")
                continue
            except Exception as exc:  # noqa: BLE001 - zarr raises codec-specific errors for damaged chunks
                problems.append(f"{name}: a chunk is damaged ({type(exc).__name__}: {str(exc).splitlines()[0]})")
                continue
            stored = _stored_chunks(arr)
            if stored is not None and stored < entry["chunks"]:
                problems.append(f"{name}: {entry['chunks'] - stored} of {entry['chunks']} chunks are missing")
            elif content_hash(data) != entry["sha256"]:
                problems.append(f"{name}: content checksum does not match the manifest")
        return problems


    def check_values(self, arrays: dict[str, np.ndarray] | None = None) -> list[str]:
        """Ranges of the columns readers index or count with → problems (every array read whole unless given;
        given arrays may hold the features' row norms, "features_norms", in place of the features)."""
        get = (lambda n: arrays[n]) if arrays is not None else self.array
        problems = []
        for name in (col.EPISODE, col.STEP, col.FRAME):
            a = get(name)
            if a.size and (a.min() < 0 or a.max() >= MAX_POSITION):
                problems.append(f"{name}: values outside 0..{MAX_POSITION - 1} ({a.min()}..{a.max()})")
        for name in (col.REGION, col.CLUSTER):
            a = get(name)
            if a.size and (a.min() < -1 or a.max() >= 1 << 16):
                problems.append(f"{name}: values outside -1..65535 ({a.min()}..{a.max()})")
        initial = get(col.INITIAL)
        if not initial.any():
            problems.append("entries/initial: no entry is an episode's first call")
        elif not np.array_equal(initial, get(col.STEP) == 0):
            problems.append("entries/initial: disagrees with entries/step (an episode's first call is its step 0)")
        history, state = get(col.HISTORY), get(col.STATE)
        if history.size and not np.array_equal(history[:, -1], state):
            problems.append("entries/history: a joint history does not end in its entry's state")
        base = get(col.NOISE_SEED) - get(col.STEP)  # the episode's seed × 1000 (entry_noise_seed)
        episode = get(col.EPISODE)
        if base.size and any(len(np.unique(base[episode == e])) > 1 for e in np.unique(episode)):
            problems.append("entries/noise_seed: not its episode's seed and its step (the noise its reference ran with)")
        for name in (col.STATE, col.HISTORY, col.FEATURES):
            a = arrays["features_norms"] if name == col.FEATURES and arrays and "features_norms" in arrays else get(name)
            if not np.all(np.isfinite(a)):
                problems.append(f"{name}: holds NaN or inf")
        problems += self.family_spec.range_problems(self, get)
        return problems

    def verify_for_serving(self) -> tuple[list[str], dict[str, np.ndarray]]:
        """What `serve` checks at start, in one read of each array → (problems, the arrays): every array's chunk count
        against the manifest (a missing chunk reads as zeros), every checksum but the features' (each of
        their chunks carries a CRC-32C that zarr checks on this read), and the value ranges. The features
        come back as the retrieval index's unit rows ("retrieval_keys"): their norms, which the index needs
        anyway, are the finiteness check, so it costs no extra pass over the largest array."""
        from runtime.retrieval import unit_rows

        problems, arrays = [], {}
        manifest = self.attrs["manifest"]
        for name in self.schema:
            try:
                arr = self.group[name]
                arrays[name] = arr[...]
            except Exception as exc:  # noqa: BLE001 - zarr raises codec-specific errors for damaged chunks
                problems.append(f"{name}: cannot be read ({type(exc).__name__}: {str(exc).splitlines()[0][:120] if str(exc) else ''})")
                continue
            stored = _stored_chunks(arr)
            if stored is not None and stored < manifest[name]["chunks"]:
                problems.append(f"{name}: {manifest[name]['chunks'] - stored} of {manifest[name]['chunks']} chunks are missing")
            elif name != col.FEATURES and content_hash(arrays[name]) != manifest[name]["sha256"]:
                problems.append(f"{name}: content checksum does not match the manifest")
        if problems:
            return problems, arrays
        arrays["retrieval_keys"], arrays["features_norms"] = unit_rows(arrays.pop(col.FEATURES))
        return self.check_values(arrays), arrays


def _stored_chunks(arr) -> int | None:
    """Chunks (or shards) actually present in the store; None when the store cannot list."""
    try:
        return int(arr.nchunks_initialized)
    except Exception:  # noqa: BLE001
        return None


def _check_attrs(url: str, attrs: dict) -> None:
    """Types, ranges and required keys of the root attributes, and their agreement with the model config."""
    import jsonschema

    from runtime.family import family_named, names

    family = attrs.get("model_family", LEGACY_FAMILY)
    if family not in names():
        raise PackError(f"{url}: attribute model_family {family!r} is not one of {list(names())}; rebuild it with "
                        "`rmuscle build-pack`")
    spec = family_named(family)
    try:
        jsonschema.validate(attrs, attrs_schema(family))
    except jsonschema.ValidationError as exc:
        where = "/".join(map(str, exc.absolute_path)) or "the root"
        raise PackError(f"{url}: attribute {where}: {exc.message[:160]}; rebuild it with `rmuscle build-pack`") from None
    try:
        cfg = spec.config_from_dict(attrs["model_config"])
    except Exception as exc:  # noqa: BLE001 - any malformed config reads the same to a user
        raise PackError(f"{url}: attribute model_config is not a model config ({type(exc).__name__}: "
                        f"{str(exc)[:120]}); rebuild it with `rmuscle build-pack`") from None
    spec.check_pack_sizes(url, attrs, cfg)
    steps = [s for g in attrs["groups"] for s in g]
    if max(steps) >= cfg.num_steps:
        raise PackError(f"{url}: attribute groups names denoise step {max(steps)}; the model has {cfg.num_steps}")


def _check_schema(url: str, group, attrs: dict) -> None:
    sizes = attrs.get("sizes") or {}
    from runtime.family import family_named

    schema = family_named(attrs.get("model_family", LEGACY_FAMILY)).pack_schema
    arrays, missing = {}, []
    for name in schema:
        try:
            arrays[name] = group[name]
        except KeyError:
            missing.append(name)
        except Exception as exc:  # noqa: BLE001 - its zarr.json is not JSON, unreadable, or not an array's
            raise PackError(f"{url}: the metadata of array {name} cannot be read ({type(exc).__name__}); "
                            "rebuild it with `rmuscle build-pack`") from None
    if missing:
        raise PackError(f"{url} is missing arrays {missing}; rebuild it with `rmuscle build-pack`")
    n = int(attrs.get("num_entries", -1))
    for name, (dtype, dims) in schema.items():
        arr = arrays[name]
        want = tuple(n if d == "N" else int(sizes[d]) for d in dims)
        if str(arr.dtype) != dtype or tuple(arr.shape) != want:
            raise PackError(f"{url}: {name} is {arr.dtype} {tuple(arr.shape)}, expected {dtype} {want}")


def is_complete_pack(path) -> bool:
    """A local directory whose root metadata says it is a finished pack (the writer sets `format` last)."""
    import json
    from pathlib import Path

    try:
        meta = json.loads((Path(path) / "zarr.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and isinstance(meta.get("attributes"), dict) and meta["attributes"].get("format") == FORMAT


def recover_swap(url) -> str | None:
    """Finish or undo a local build killed during its swap (old pack → PACK.old-*, new PACK.tmp-* →
    PACK) → what was done, or None. With PACK missing, the finished new pack goes into place (else the
    old one goes back); with PACK in place, the `.old-*` leftovers are removed."""
    import glob
    import os
    import shutil
    from pathlib import Path

    url = str(url)
    if "://" in url and not url.startswith("file://"):
        return None  # object stores have no rename: the writer's copy keeps the root metadata last instead
    p = Path(url.removeprefix("file://"))
    if not p.parent.is_dir():
        return None
    olds = sorted(p.parent.glob(glob.escape(p.name) + ".old-*"), key=lambda q: q.stat().st_mtime)
    if not olds:
        return None
    done = None
    if not p.exists():
        finished = sorted((t for t in p.parent.glob(glob.escape(p.name) + ".tmp-*") if is_complete_pack(t)),
                          key=lambda q: q.stat().st_mtime)
        if finished:
            os.rename(finished[-1], p)
            done = f"{p.name}: a build was interrupted while swapping packs; its finished new pack was put in place"
        else:
            os.rename(olds.pop(), p)
            done = f"{p.name}: a build was interrupted while swapping packs; the previous pack was put back"
    if is_complete_pack(p):
        for old in olds:
            shutil.rmtree(old, ignore_errors=True) if old.is_dir() else old.unlink(missing_ok=True)
        done = done or f"{p.name}: removed {len(olds)} leftover(s) of an interrupted swap"
    return done


def open_pack(url, storage_options: dict | None = None) -> Pack:
    """Open and check format, version and schema; raise `PackError` naming the problem. A local pack
    left half-swapped by a killed build is restored first (`recover_swap`)."""
    import zarr

    url = str(url)
    recover_swap(url)
    _refuse_links(url)
    try:
        group = zarr.open_group(open_store(url, "r", storage_options), mode="r")
    except (FileNotFoundError, KeyError, ValueError, TypeError) as exc:
        raise PackError(f"{url} is not a zarr store ({type(exc).__name__}); pass a pack built by `rmuscle build-pack`") from exc
    except Exception as exc:  # noqa: BLE001 - zarr's own error classes differ by version
        if type(exc).__name__ in ("GroupNotFoundError", "NodeNotFoundError", "ContainsArrayError", "NodeTypeValidationError"):
            raise PackError(f"{url} is not a zarr group; pass a pack built by `rmuscle build-pack`") from exc
        raise
    attrs = group.attrs.asdict()
    if attrs.get("format") != FORMAT:
        raise PackError(f"{url} is a zarr store but not an rMuscle pack (no format={FORMAT!r} attribute, "
                        "or the build did not finish); rebuild it with `rmuscle build-pack`")
    version = attrs.get("format_version")
    if version not in SUPPORTED_VERSIONS:
        raise PackError(f"{url} has pack format_version {version!r}; this rMuscle reads {list(SUPPORTED_VERSIONS)} "
                        "— upgrade rMuscle or rebuild the pack")
    if attrs.get("num_entries") == 0:
        raise PackError(f"{url} holds no entries; build it from episodes with at least one policy call")
    _check_attrs(url, attrs)
    _check_schema(url, group, attrs)
    return Pack(url, group, attrs)


def _refuse_links(url: str) -> None:
    """A local pack holds plain files only: a symlink inside it (an array's zarr.json pointing at another file)
    is refused naming it, before zarr follows it."""
    import os
    from pathlib import Path

    if "://" in url and not url.startswith("file://"):
        return
    root = Path(url.removeprefix("file://"))
    if not root.is_dir():
        return
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            if p.is_symlink():
                raise PackError(f"{url}: {p.relative_to(root)} is a symbolic link; a pack holds plain files only: "
                                "rebuild it with `rmuscle build-pack`")


def family_mismatch(pack: Pack, family: str) -> str | None:
    """Why `pack` cannot serve a model of `family` (completing "PACK …"), or None when it can."""
    from runtime.family import family_named

    if pack.family == family:
        return None
    return (f"is a {pack.family_spec.label} pack, the model given is {family_named(family).label}; "
            "build a pack for it with `rmuscle build-pack --model` that checkpoint")


def config_mismatch(pack: Pack, cfg) -> str | None:
    """The first size in which the pack's `model_config` differs from the model's config `cfg` (precision
    aside: a pack serves either), as "expert.mlp_dim 128, the model's 64"; None when they agree. The
    fingerprint names the weights; this is what the gathers and reconstructions index with."""
    def flat(d: dict, prefix: str = "") -> dict:
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out

    mine, theirs = flat(cfg.to_dict()), flat(pack.model_config.to_dict())
    for key in sorted(set(mine) | set(theirs)):
        if key != "dtype" and mine.get(key) != theirs.get(key):
            return f"{key} {theirs.get(key)!r}, the model's {mine.get(key)!r}"
    return None


def check_fingerprint(pack: Pack, fingerprint: str, family: str | None = None, cfg=None) -> None:
    """The pack was built for this model: its family first (one line naming both), then its weights, then
    (given the model's `cfg`) the sizes its `model_config` attribute states."""
    reason = family_mismatch(pack, family) if family is not None else None
    if reason is not None:
        raise FamilyMismatch(f"{pack.pack_id} ({pack.url}) {reason}")
    if pack.model_fingerprint != fingerprint:
        raise FingerprintMismatch(f"{pack.url} was built for model {pack.model_fingerprint}, the model given is "
                                  f"{fingerprint}; rebuild the pack with this model (`rmuscle build-pack --model`)")
    differs = config_mismatch(pack, cfg) if cfg is not None else None
    if differs is not None:
        raise FingerprintMismatch(f"{pack.url}: its model_config attribute does not describe the model it names "
                                  f"({differs}); the pack is damaged: rebuild it (`rmuscle build-pack`)")


def pack_versions(pack: Pack) -> list[dict]:
    """The versions of `pack`'s task beside it (a `--pack-dir` a learner grows), oldest first; only
    for local packs."""
    from pathlib import Path

    if "://" in pack.url and not pack.url.startswith("file://"):
        return [{"version": pack.version, "pack": pack.url.rstrip("/").rsplit("/", 1)[-1], "entries": pack.num_entries}]
    rows = []
    for p in sorted(Path(pack.url.removeprefix("file://")).parent.glob("*.zarr")):
        if ".tmp-" in p.name or ".old-" in p.name:
            continue
        try:
            other = open_pack(p) if str(p) != pack.url else pack
        except (PackError, OSError, ValueError):  # a damaged neighbour is not this pack's version
            continue
        if other.task == pack.task:
            rows.append({"version": other.version, "pack": p.name, "entries": other.num_entries,
                         "episodes": int(other.attrs.get("num_episodes", 0)), "created": other.attrs.get("created"),
                         "parent": other.attrs.get("parent")})
    return sorted(rows, key=lambda r: r["version"])


def pack_summary(pack: Pack, window: int = 20) -> dict:
    """What `rmuscle inspect` shows: identity, contents, ratios, and memory estimates."""
    a = pack.attrs
    regions = np.bincount(pack.array(col.REGION), minlength=max(a["regions"]) + 1 if a["regions"] else 0)
    clusters = pack.array(col.CLUSTER)
    cfg = pack.model_config
    m_fp32, m_bf16 = pack.entry_nbytes(4), pack.entry_nbytes(2)
    return {
        "model_family": pack.family, "pack": pack.url, "format": a["format"], "format_version": a["format_version"], "task": a["task"],
        "instructions": a["instructions"], "entries": pack.num_entries, "episodes": a["num_episodes"],
        "initial_entries": int(pack.array(col.INITIAL).sum()),
        "regions": {int(r): int(c) for r, c in enumerate(regions) if c},
        "clusters": {int(c): int((clusters == c).sum()) for c in np.unique(clusters)},
        "rho_p": a["rho_p"], "rho_n": a["rho_n"], "groups": a["groups"], "feature_layer": a.get("feature_layer"),
        "model_fingerprint": a["model_fingerprint"], "model_config": cfg.name, "cameras": a["cameras"],
        "precision": pack.precision,
        # which LeRobot's conventions the model that built it follows (runtime/lerobot_format.py; older packs: none)
        "lerobot_format": a.get("lerobot_format"),
        "bytes": pack.nbytes_stored(), "bytes_per_entry": pack.nbytes_stored() / pack.num_entries,
        "entry_bytes_reconstructed_fp32": m_fp32, "entry_bytes_reconstructed_bf16": m_bf16,
        "window_entries": window, "window_bytes_fp32": window * m_fp32, "window_bytes_bf16": window * m_bf16,
        "created": a["created"], "tool_version": a["tool_version"],
        "id": pack.pack_id, "version": pack.version, "parent": a.get("parent"),
        "arm_layout": pack.arm_layout.to_dict(), "sources": a.get("sources"), "versions": pack_versions(pack),
    }


def __getattr__(name: str):
    """`ATTRS_SCHEMA`, π0.5's attribute schema, made when asked for (`attrs_schema(family)` gives each family's)."""
    if name == "ATTRS_SCHEMA":
        return attrs_schema(LEGACY_FAMILY)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
