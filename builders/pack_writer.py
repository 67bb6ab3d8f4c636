"""Writing task packs atomically, to local paths and fsspec URLs.

The pack is built in a temporary sibling (`PACK.tmp-<id>`) whose root group carries no
`format` attribute until every array is written; then it replaces PACK. Locally that is two
renames (old PACK aside, new into place); on object stores, where there is no rename, the old
root metadata is removed first, the arrays are copied, and the root metadata goes last — so at
no moment does a partial pack read as valid. A killed build leaves the previous pack untouched
(it is only touched after the new one is complete) plus a stale temporary sibling, which the
next build removes.

Chunking (measured, see BENCHMARKS.md "pack"): per-entry arrays that are large (ViT features,
masks) get one entry per chunk, packed into shards of 64 entries (few objects on S3, one
chunk read per entry); the small per-entry columns are one chunk each. zstd level 3, then a
CRC-32C checksum so a damaged chunk raises on read.
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

import numpy as np

from runtime.pack import FORMAT, FORMAT_VERSION, content_hash, open_store
from runtime import pack_schema as col

SHARD_ENTRIES = 64
PER_ENTRY_CHUNKED = (col.FEATURES, col.MASKS)


def _is_url(url: str) -> bool:
    return "://" in url and not url.startswith("file://")


def _fs(url: str, storage_options: dict | None):
    import fsspec

    fs, path = fsspec.core.url_to_fs(url, **(storage_options or {}))
    return fs, path


def _codecs():
    from zarr.codecs import Crc32cCodec, ZstdCodec

    return [ZstdCodec(level=3), Crc32cCodec()]


def _layout(name: str, shape: tuple[int, ...], shard_entries: int) -> tuple[tuple, tuple | None, int]:
    """→ chunks, shards, number of stored objects."""
    n = shape[0]
    if name in PER_ENTRY_CHUNKED:
        shard = min(shard_entries, n)
        return (1, *shape[1:]), (shard, *shape[1:]), -(-n // shard)
    return shape, None, 1


def write_arrays(url: str, arrays: dict[str, np.ndarray], storage_options: dict | None = None,
                 shard_entries: int = SHARD_ENTRIES) -> dict:
    """Write arrays into a fresh zarr group at url (no pack attributes yet) → manifest."""
    import zarr

    group = zarr.open_group(open_store(url, "w", storage_options), mode="w")
    manifest = {}
    for name, data in arrays.items():
        chunks, shards, objects = _layout(name, data.shape, shard_entries)
        arr = group.create_array(name, shape=data.shape, dtype=data.dtype, chunks=chunks, shards=shards,
                                 compressors=_codecs(), fill_value=0)
        arr[...] = data
        manifest[name] = {"sha256": content_hash(data), "chunks": int(arr.nchunks_initialized), "objects": objects,
                          "shape": list(data.shape), "dtype": str(data.dtype)}
    return manifest


def finish(url: str, attrs: dict, storage_options: dict | None = None) -> None:
    """Set the root attributes (format last of all): from here on the group reads as a pack."""
    import zarr

    group = zarr.open_group(open_store(url, "r+", storage_options), mode="r+")
    group.attrs.update({**attrs, "format": FORMAT, "format_version": FORMAT_VERSION})


def stored_bytes(url: str, storage_options: dict | None = None) -> int:
    if _is_url(url):
        fs, path = _fs(url, storage_options)
        return int(fs.du(path))
    return sum(f.stat().st_size for f in Path(url).rglob("*") if f.is_file())


def check_target(url: str, overwrite: bool, storage_options: dict | None = None) -> None:
    """Before any compute: refuse an `--out` that holds something other than a pack (a dataset, a
    file), a pack unless `overwrite`, and a local place that cannot be written."""
    from runtime.errors import BadInputError
    from runtime.pack import is_complete_pack, recover_swap

    if _is_url(url):
        fs, path = _fs(url, storage_options)
        if fs.exists(path):
            root = f"{path.rstrip('/')}/zarr.json"
            is_pack = fs.exists(root) and FORMAT in fs.cat(root).decode("utf-8", "replace")
            _refuse_existing(url, None if is_pack else "not an rMuscle pack", overwrite)
        return
    from runtime.jsonio import check_writable

    if not url.strip():
        raise BadInputError("--out is empty; give the pack's path")
    recover_swap(url)
    p = Path(url.removeprefix("file://"))
    if p.exists() or p.is_symlink():
        what = None if is_complete_pack(p) else (
            "a LeRobot dataset" if (p / "meta" / "info.json").is_file() else ("a file" if p.is_file() else "not an rMuscle pack"))
        _refuse_existing(url, what, overwrite)
    if p.parent.exists() and not p.parent.is_dir():
        raise BadInputError(f"cannot write {url}: {p.parent} is not a writable directory; choose another --out")
    check_writable(p, "pack", replaced_whole=True)  # its parent is made, and probed with a file


def _refuse_existing(url: str, not_a_pack: str | None, overwrite: bool) -> None:
    """`--out` exists: what is not a pack is never replaced, a pack only with `overwrite`."""
    from runtime.errors import BadInputError

    if not_a_pack is not None:
        raise BadInputError(f"{url} exists and is {not_a_pack}; build-pack never replaces it: choose another --out")
    if not overwrite:
        raise BadInputError(f"{url} already holds a pack; pass --overwrite to replace it, or choose another --out")


def remove_stale_temporaries(url: str, storage_options: dict | None = None) -> None:
    if _is_url(url):
        fs, path = _fs(url, storage_options)
        parent, name = path.rsplit("/", 1)
        for p in fs.ls(parent, detail=False) if fs.exists(parent) else []:
            if p.rstrip("/").rsplit("/", 1)[-1].startswith(name + ".tmp-"):
                fs.rm(p, recursive=True)
        return
    p = Path(url)
    for sib in p.parent.glob(p.name + ".tmp-*") if p.parent.is_dir() else []:
        shutil.rmtree(sib, ignore_errors=True)


def temporary_sibling(url: str) -> str:
    return f"{str(url).rstrip('/')}.tmp-{uuid.uuid4().hex[:8]}"


def replace(tmp: str, url: str, storage_options: dict | None = None) -> None:
    """Move the finished pack at tmp to url, replacing what is there."""
    if not _is_url(url):
        final = Path(url)
        old = None
        if final.exists():
            old = final.with_name(f"{final.name}.old-{uuid.uuid4().hex[:8]}")
            os.rename(final, old)
        os.rename(tmp, final)
        if old is not None:
            shutil.rmtree(old) if old.is_dir() else old.unlink()
        return
    fs, src = _fs(tmp, storage_options)
    _, dst = _fs(url, storage_options)
    if fs.exists(dst):
        if fs.exists(f"{dst}/zarr.json"):
            fs.rm(f"{dst}/zarr.json")  # the old pack stops reading as valid before any of it changes
        fs.rm(dst, recursive=True)
    files = sorted(fs.find(src))
    root_meta = f"{src}/zarr.json"
    for f in files:
        if f != root_meta:
            fs.copy(f, dst + f[len(src):])
    fs.copy(root_meta, f"{dst}/zarr.json")  # last: only now is the new pack valid
    fs.rm(src, recursive=True)
