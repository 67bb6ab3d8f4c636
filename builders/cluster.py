"""`rmuscle cluster`: group recorded policy calls by what the cameras see, find the clusters
with too few references, and record more episodes aimed at them (paper §5, second round).

Features per call are the model's intermediate ViT features at the retrieval layer (the same
vectors retrieval compares), flattened; or, with `features="image"`, a cheap embedding: each
camera average-pooled to 8x8 RGB. Both are standardised and reduced with PCA before k-means;
k is given or chosen by silhouette score.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from builders.episodes import Calls, load_calls
from runtime.errors import BadInputError


def pooled_embedding(frames: list[np.ndarray], grid: int = 8) -> np.ndarray:
    """One observation's cameras (uint8 [H, W, 3], any size) → standardised RGB average-pooled to
    grid x grid each, concatenated: [cams·grid²·3]."""
    parts = []
    for frame in frames:
        img = frame.astype(np.float32) / 255.0
        # per-image, per-channel standardisation: lighting changes drop out, objects stay
        img = (img - img.mean(axis=(0, 1))) / (img.std(axis=(0, 1)) + 1e-3)
        sh, sw = max(1, img.shape[0] // grid), max(1, img.shape[1] // grid)
        img = img[: sh * grid, : sw * grid]
        parts.append(img.reshape(grid, sh, grid, sw, 3).mean(axis=(1, 3)).ravel())
    return np.concatenate(parts)


def image_embedding(calls: Calls) -> np.ndarray:
    """Cheap embedding per call: `pooled_embedding` of its cameras → [N, cams·192]."""
    return np.stack([pooled_embedding([c.images[cam] for cam in calls.cameras]) for c in calls.calls])


def model_features(calls: Calls, model="embedded", batch: int = 32) -> np.ndarray:
    """Flattened intermediate ViT features at the model's retrieval layer → [N, P·Dv] (images resized
    with padding to the model's input, as in every call); for X-VLA its packs' retrieval key."""
    from runtime.family import runner_for
    from runtime.observation import Observation
    from runtime.policy import load_bundle

    bundle = load_bundle(model)
    missing = set(bundle.spec.cameras) - set(calls.cameras)
    if missing:
        raise BadInputError(f"the model sees cameras {sorted(bundle.spec.cameras)} but {calls.root} has "
                            f"{sorted(calls.cameras)}; record with this model's cameras or pass --features image")
    return runner_for(bundle).retrieval_keys([Observation(c.images, c.state, c.task) for c in calls.calls], batch)


def cluster_features(x: np.ndarray, k: int | None = None, seed: int = 0, k_max: int = 8) -> tuple[np.ndarray, int, dict]:
    """Standardise → PCA → k-means; k by silhouette when not given. → labels, k, scores."""
    from sklearn.cluster import KMeans
    from sklearn.decomposition import PCA
    from sklearn.metrics import silhouette_score
    from sklearn.preprocessing import StandardScaler

    n = len(x)
    if n < 3:
        raise BadInputError(f"clustering needs at least 3 policy calls, got {n}; record more episodes")
    z = StandardScaler().fit_transform(x)
    z = PCA(n_components=min(32, n - 1, z.shape[1]), random_state=seed).fit_transform(z)
    if k is not None:
        if not 2 <= k < n:
            raise BadInputError(f"--k must be in 2..{n - 1} for {n} calls, got {k}")
        return KMeans(k, n_init=10, random_state=seed).fit_predict(z), k, {}
    scores, best = {}, None
    for kk in range(2, min(k_max, n - 1) + 1):
        labels = KMeans(kk, n_init=10, random_state=seed).fit_predict(z)
        scores[kk] = float(silhouette_score(z, labels))
        if best is None or scores[kk] > scores[best[0]]:
            best = (kk, labels)
    return best[1], best[0], scores


@dataclass
class ClusterInfo:
    cluster: int
    size: int
    regions: dict[int, int]
    tasks: dict[str, int]
    under_represented: bool


@dataclass
class ClusterReport:
    dataset: str
    features: str
    calls: int
    k: int
    silhouette: dict[int, float]
    threshold: int
    clusters: list[ClusterInfo]
    fill: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # what was inferred from the dataset (references, regions)

    @property
    def under_represented(self) -> list[int]:
        return [c.cluster for c in self.clusters if c.under_represented]

    def as_dict(self) -> dict:
        d = asdict(self)
        d["under_represented"] = self.under_represented
        d["smallest"] = min(c.size for c in self.clusters)
        return d


def summarise(calls: Calls, labels: np.ndarray, k: int, threshold: int) -> list[ClusterInfo]:
    out = []
    for j in range(k):
        members = [c for c, l in zip(calls.calls, labels) if l == j]
        regions, tasks = {}, {}
        for m in members:
            regions[m.region] = regions.get(m.region, 0) + 1
            tasks[m.task] = tasks.get(m.task, 0) + 1
        out.append(ClusterInfo(j, len(members), dict(sorted(regions.items())), tasks, len(members) < threshold))
    return out


def _features(calls: Calls, kind: str, model) -> np.ndarray:
    if kind == "image":
        return image_embedding(calls)
    if kind == "model":
        return model_features(calls, model)
    raise BadInputError(f"--features must be 'model' or 'image', got {kind!r}")


def _load(root: Path, features: str, model, source):
    from runtime.policy import load_bundle

    if features == "image":
        return load_calls(root, source=source), model
    bundle = load_bundle(model)
    return load_calls(root, spec=bundle.spec, source=source, call_every=bundle.call_every), bundle


def analyse(root: Path, k: int | None = None, features: str = "model", model="embedded", seed: int = 0,
            min_size: int | None = None, source=None) -> tuple[ClusterReport, Calls, np.ndarray, np.ndarray]:
    """`model`: 'embedded', a checkpoint directory or a loaded `Bundle`; `source`: a `CallSource`
    for datasets rMuscle did not record."""
    calls, model = _load(root, features, model, source)
    x = _features(calls, features, model)
    labels, k, scores = cluster_features(x, k, seed)
    threshold = min_size if min_size is not None else max(2, math.ceil(0.5 * len(x) / k))
    report = ClusterReport(str(root), features, len(x), k, scores, threshold, summarise(calls, labels, k, threshold),
                           notes=list(calls.notes))
    return report, calls, x, labels


def fill(root: Path, report: ClusterReport, calls: Calls, labels: np.ndarray, episodes: int | None = None,
         features: str = "model", model="embedded", seed: int = 0, rounds: int = 3,
         on_round: Callable[[int, list[int]], None] | None = None) -> tuple[ClusterReport, Calls, np.ndarray, np.ndarray]:
    """Record episodes in the regions of under-represented clusters until none is left (or `rounds`)."""
    from builders.record import RecordSettings, record

    meta = calls.meta["settings"]
    if calls.meta.get("tool") != "rmuscle" or "episodes_per_region" not in meta:
        raise BadInputError(f"--fill records more episodes on the synthetic workstation, and {root} was recorded "
                            f"elsewhere: record more episodes on your robot for clusters {report.under_represented}")
    x = None
    for rnd in range(rounds):
        small = report.under_represented
        if not small:
            break
        regions = sorted({max(c.regions, key=c.regions.get) for c in report.clusters if c.cluster in small and c.regions})
        if on_round:
            on_round(rnd, regions)
        base = {k: v for k, v in meta.items() if k in RecordSettings.__dataclass_fields__}
        base.update(region_list=regions, episodes_per_region=episodes or meta["episodes_per_region"],
                    seed=meta["seed"] + 1000 * (rnd + 1 + len(report.fill)))
        s = RecordSettings(**base)
        summary = record(root, s, append=True)
        calls, model = _load(root, features, model, None)
        x = _features(calls, features, model)
        labels, _, _ = cluster_features(x, report.k, seed)
        before = {c.cluster: c.size for c in report.clusters}
        report = ClusterReport(report.dataset, features, len(x), report.k, report.silhouette, report.threshold,
                               summarise(calls, labels, report.k, report.threshold),
                               report.fill + [{"round": rnd, "regions": regions, "episodes": summary.recorded,
                                               "sizes_before": before}], notes=report.notes)
    if x is None:
        x = _features(calls, features, model)
    return report, calls, x, labels


def plot(x: np.ndarray, labels: np.ndarray, report: ClusterReport, path: Path) -> Path:
    """2-D PCA of the call features coloured by cluster; under-represented clusters as crosses."""
    import matplotlib
    from matplotlib.figure import Figure
    from sklearn.decomposition import PCA
    from sklearn.preprocessing import StandardScaler

    xy = PCA(n_components=2, random_state=0).fit_transform(StandardScaler().fit_transform(x))
    fig = Figure(figsize=(6.4, 4.8), dpi=110)  # no pyplot: no backend or global figure state for the process
    ax = fig.subplots()
    cmap = matplotlib.colormaps["tab10"]
    for c in report.clusters:
        m = labels == c.cluster
        ax.scatter(xy[m, 0], xy[m, 1], s=40 if c.under_represented else 18, marker="x" if c.under_represented else "o",
                   color=cmap(c.cluster % 10), label=f"cluster {c.cluster} (n={c.size}){' — under-represented' if c.under_represented else ''}")
    ax.set_title(f"{Path(report.dataset).name}: {report.calls} policy calls, k={report.k} ({report.features} features)")
    ax.set_xlabel("PC 1")
    ax.set_ylabel("PC 2")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def write_report(report: ClusterReport, path: Path) -> Path:
    from runtime.jsonio import write_json_atomic

    return write_json_atomic(path, report.as_dict())
