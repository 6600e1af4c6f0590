"""Figures of the report, each a pure function from arrays to PNG bytes (matplotlib, Agg backend).

Every function takes plain numbers (lists or arrays) so that what a figure shows is exactly what
``metrics.json`` holds; none of them computes a metric.
"""

from __future__ import annotations

import io
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = [
    "loss_curves_png",
    "correlation_heatmap_png",
    "band_reward_boxplot_png",
    "tracking_traces_png",
    "grid_snapshots_png",
]

_DPI = 90


def _to_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def loss_curves_png(curves: Mapping[str, Mapping[str, Sequence[float | None]]]) -> bytes:
    """Training and validation loss per model.

    Parameters
    ----------
    curves : {name: {"step": [..], "train_loss": [..], "val_loss": [.. or None]}}
    """
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    for i, (name, c) in enumerate(curves.items()):
        color = f"C{i}"
        step = np.asarray(c["step"], float)
        ax.plot(step, np.asarray(c["train_loss"], float), color=color, alpha=0.6, label=f"{name} train")
        val = [(s, v) for s, v in zip(c["step"], c.get("val_loss", [])) if v is not None]
        if val:
            vs, vv = zip(*val)
            ax.plot(vs, vv, "o-", color=color, ms=3, label=f"{name} val")
    ax.set_xlabel("training step")
    ax.set_ylabel("loss (MSE on noise)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return _to_png(fig)


def correlation_heatmap_png(matrix: Sequence[Sequence[float]], channels: Sequence[str], title: str) -> bytes:
    """A C×C correlation matrix (rows generated, columns true) with every value written in its cell."""
    m = np.asarray(matrix, float)
    fig, ax = plt.subplots(figsize=(3.9, 3.4))
    im = ax.imshow(np.nan_to_num(m, nan=0.0), vmin=-1, vmax=1, cmap="RdBu_r")
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            txt = "nan" if np.isnan(m[i, j]) else f"{m[i, j]:.2f}"
            ax.text(j, i, txt, ha="center", va="center", fontsize=7,
                    color="white" if abs(np.nan_to_num(m[i, j])) > 0.6 else "black")
    ax.set_xticks(range(len(channels)), channels, rotation=45, fontsize=7)
    ax.set_yticks(range(len(channels)), channels, fontsize=7)
    ax.set_xlabel("true")
    ax.set_ylabel("generated")
    ax.set_title(title, fontsize=8)
    fig.colorbar(im, ax=ax, fraction=0.046)
    return _to_png(fig)


def band_reward_boxplot_png(rewards: Mapping[str, Mapping[str, Sequence[float]]]) -> bytes:
    """Per-episode band rewards: one panel per scenario, one box per controller.

    Parameters
    ----------
    rewards : {scenario: {controller: [per-episode band reward]}}
    """
    scenarios = list(rewards)
    fig, axes = plt.subplots(1, len(scenarios), figsize=(4.2 * len(scenarios), 3.4), squeeze=False)
    for ax, sc in zip(axes[0], scenarios):
        names = list(rewards[sc])
        ax.boxplot([np.asarray(rewards[sc][n], float) for n in names], showmeans=False)
        ax.set_xticks(range(1, len(names) + 1), names, rotation=40, fontsize=7, ha="right")
        ax.set_ylim(0.0, 1.05)
        ax.set_title(f"scenario: {sc}", fontsize=9)
        ax.set_ylabel("band reward")
        ax.grid(axis="y", alpha=0.3)
    return _to_png(fig)


def tracking_traces_png(traces: Mapping[str, Mapping[str, Sequence[Sequence[float]]]], cells: Sequence[str]) -> bytes:
    """State and setpoint over time of a few cells, one row per cell, one line per controller.

    Parameters
    ----------
    traces : {controller: {"s": [cell][t], "sp": [cell][t]}}; every controller ran the same episode
    cells : label of each traced cell, e.g. "(3, 5)"
    """
    ncell = len(cells)
    fig, axes = plt.subplots(ncell, 1, figsize=(6.5, 1.9 * ncell), squeeze=False, sharex=True)
    first = next(iter(traces.values()))
    for k in range(ncell):
        ax = axes[k, 0]
        ax.plot(np.asarray(first["sp"][k]), "k--", lw=1.2, label="setpoint")
        for i, (name, tr) in enumerate(traces.items()):
            ax.plot(np.asarray(tr["s"][k]), color=f"C{i}", lw=1, label=name)
        ax.set_ylabel(f"s {cells[k]}", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=4)
    axes[-1, 0].set_xlabel("step t")
    return _to_png(fig)


def grid_snapshots_png(frames: Mapping[str, Sequence[np.ndarray]], times: Sequence[int]) -> bytes:
    """N×N snapshots of several fields (rows: s, a, setpoint, error) at a few times (columns)."""
    names = list(frames)
    fig, axes = plt.subplots(len(names), len(times), figsize=(1.7 * len(times), 1.7 * len(names)), squeeze=False)
    for r, name in enumerate(names):
        stack = np.asarray(frames[name], float)
        lim = float(np.max(np.abs(stack))) or 1.0
        for c, t in enumerate(times):
            ax = axes[r, c]
            ax.imshow(stack[c], vmin=-lim, vmax=lim, cmap="RdBu_r")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"t = {t}", fontsize=8)
            if c == 0:
                ax.set_ylabel(name, fontsize=8)
    return _to_png(fig)
