"""The profile's figures, as PNGs a user can put next to the paper's."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _subplots(*args, figsize=None, **kw):
    """A figure of its own (matplotlib's object API: no pyplot state, no backend chosen for the process)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kw)


def _save(fig, path: Path) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return str(path)


def token_coverage(profile: dict, path: Path) -> str:
    f = profile["fractions"]
    tc = profile["token_coverage"]
    layers = sorted(tc["per_layer"], key=int)
    shown = sorted({layers[0], layers[-1]}, key=int) if len(layers) > 1 else []
    panels = [("average over layers" if shown else f"layer {layers[0]}", tc["mean"])] + [(f"layer {l}", tc["per_layer"][l]) for l in shown]
    fig, axes = _subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    for ax, (title, curves) in zip(axes[0], panels):
        ax.plot(f, curves["input_ranked"], "o-", label="input-drift ranking")
        ax.plot(f, curves["optimal"], "s--", label="optimal (by output change)")
        ax.plot(f, curves["random"], ":", color="grey", label="random")
        ax.axvline(profile["rho_p"], color="red", lw=0.8)
        ax.set(title=title, xlabel="fraction of visual tokens recomputed", ylabel="share of FFN output change", ylim=(0, 1.02))
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    return _save(fig, path)


def neuron_coverage(profile: dict, path: Path) -> str:
    f = profile["fractions"]
    fig, ax = _subplots(figsize=(5.2, 3.8))
    for l, curve in sorted(profile["neuron_coverage"]["per_layer"].items(), key=lambda kv: int(kv[0])):
        ax.plot(f, curve, lw=1, label=f"layer {l}")
    ax.plot(f, profile["neuron_coverage"]["mean"], "k-", lw=2.2, label="mean")
    ax.axvline(profile["rho_n"], color="red", lw=0.8)
    ax.set(xlabel="fraction of neurons kept", ylabel="share of contribution score", ylim=(0, 1.02),
           title="denoising FFN neuron coverage")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path)


def overlap(profile: dict, path: Path) -> str:
    o = profile["overlap"]
    labels, vals, errs = [], [], []
    for key, label in (("same_task", "same task"), ("different_task", "different tasks")):
        if o.get(key) is not None:
            labels.append(label)
            vals.append(o[key])
            lo, hi = o[f"{key}_range"]
            errs.append([o[key] - lo, hi - o[key]])
    fig, ax = _subplots(figsize=(4.2, 3.6))
    ax.bar(labels, vals, yerr=np.array(errs).T if errs else None, capsize=6, color=["tab:blue", "tab:orange"][: len(vals)])
    for i, v in enumerate(vals):
        ax.text(i, v + 0.02, f"{100 * v:.0f} %", ha="center")
    ax.set(ylim=(0, 1.1), ylabel=f"important-neuron overlap (top {o['k']})", title="neuron overlap across executions")
    return _save(fig, path)


def group_masks(profile: dict, path: Path) -> str:
    g = profile["group_masks"]
    steps = np.arange(len(g["step_specific"]))
    fig, ax = _subplots(figsize=(5.2, 3.6))
    for key, label, style in (("step_specific", "step-specific", "o-"), ("one_shared", "one shared mask", "s--"),
                              ("two_groups", "two group masks", "^-")):
        ax.plot(steps, g[key], style, label=label)
    ax.set(xlabel="denoising step", ylabel="share of current top-k in the mask", ylim=(0, 1.02),
           title="important-neuron coverage of reference masks")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def success_latency(methods: dict, path: Path, title: str = "success vs latency") -> str:
    fig, ax = _subplots(figsize=(6.4, 4.2))
    markers = "osD^v<>P*X"
    for i, (name, r) in enumerate(methods.items()):
        ax.errorbar(r["latency_ms"], r["success_rate"], fmt=markers[i % len(markers)], capsize=3, ms=7,
                    yerr=[[r["success_rate"] - r["success_ci95"][0]], [r["success_ci95"][1] - r["success_rate"]]],
                    label=f"{name} ({'–' if r['avg_calls'] is None else format(r['avg_calls'], '.1f')} calls)")
    ax.set(xlabel="median latency per call (ms)", ylabel="success rate (95 % CI)", ylim=(-0.05, 1.05), title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    return _save(fig, path)
