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
    "controller_snapshots_png",
    "correlation_axes",
    "correlation_caption",
    "correlation_title",
    "METHOD_WORDS",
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


METHOD_WORDS = {
    "complete": "complete generation (nothing known)",
    "partial": "partial channel generation (all channels but one known, each in turn)",
    "pure-setpoint": "pure setpoint (only the action generated)",
}
"""The offline methods in words, for titles and captions."""


def correlation_axes(method: str) -> dict:
    """Axis labels of a method's correlation matrix: what is correlated with what."""
    if method == "complete":
        return {"ylabel": "generated channel", "xlabel": "generated channel (same samples)"}
    return {"ylabel": "generated channel", "xlabel": "true channel of the same held-out window"}


def correlation_caption(model: str, method: str) -> str:
    """One sentence saying what a correlation matrix correlates, for the report."""
    words = METHOD_WORDS.get(method, method)
    if method == "complete":
        return (f"Model {model}, {words}: correlation between the channels of the generated windows themselves "
                f"(generated against generated; samples are not paired with held-out windows, so this shows the "
                f"structure the model learnt, not accuracy; the diagonal is 1 by definition).")
    if method == "partial":
        return (f"Model {model}, {words}: row i is channel i generated with every other channel known, "
                f"correlated with the true channels of the same held-out windows.")
    return (f"Model {model}, {words}: each generated channel correlated with each true channel of the same "
            f"held-out windows (known channels are copied in, so their diagonal is 1).")


def correlation_title(model: str, method: str) -> str:
    return f"{model}: {METHOD_WORDS.get(method, method)}"


def correlation_heatmap_png(matrix: Sequence[Sequence[float]], channels: Sequence[str], title: str, *,
                            ylabel: str = "generated", xlabel: str = "true") -> bytes:
    """A C×C correlation matrix (rows ``ylabel``, columns ``xlabel``) with every value written in its cell
    and a colour bar of Pearson's r; undefined entries are written "n/a"."""
    m = np.asarray(matrix, float)
    fig, ax = plt.subplots(figsize=(3.9, 3.4))
    im = ax.imshow(np.nan_to_num(m, nan=0.0), vmin=-1, vmax=1, cmap="RdBu_r")
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            txt = "n/a" if np.isnan(m[i, j]) else f"{m[i, j]:.2f}"
            ax.text(j, i, txt, ha="center", va="center", fontsize=7,
                    color="white" if abs(np.nan_to_num(m[i, j])) > 0.6 else "black")
    ax.set_xticks(range(len(channels)), channels, rotation=45, fontsize=7)
    ax.set_yticks(range(len(channels)), channels, fontsize=7)
    ax.set_xlabel(xlabel, fontsize=8)
    ax.set_ylabel(ylabel, fontsize=8)
    ax.set_title(title, fontsize=8, wrap=True)
    cb = fig.colorbar(im, ax=ax, fraction=0.046)
    cb.set_label("Pearson correlation r (no unit)", fontsize=7)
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


def grid_snapshots_png(frames: Mapping[str, Sequence[np.ndarray]], times: Sequence[int],
                       units: Mapping[str, str] | None = None) -> bytes:
    """N×N snapshots of several fields (rows: s, a, setpoint, error) at a few times (columns), a colour bar
    per row labelled with the field and its unit (``units[name]``, default "plant output units")."""
    units = {} if units is None else units
    names = list(frames)
    fig, axes = plt.subplots(len(names), len(times), figsize=(1.7 * len(times), 1.7 * len(names)), squeeze=False)
    for r, name in enumerate(names):
        stack = np.asarray(frames[name], float)
        lim = float(np.max(np.abs(stack))) or 1.0
        for c, t in enumerate(times):
            ax = axes[r, c]
            im = ax.imshow(stack[c], vmin=-lim, vmax=lim, cmap="RdBu_r")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"t = {t}", fontsize=8)
            if c == 0:
                ax.set_ylabel(name, fontsize=8)
        cb = fig.colorbar(im, ax=list(axes[r, :]), fraction=0.03)
        cb.set_label(f"{name} ({units.get(name, 'plant output units')})" if units is not None else name, fontsize=6)
    return _to_png(fig)


def controller_snapshots_png(setpoint: np.ndarray, frames: Mapping[str, Mapping[str, np.ndarray]], t: int) -> bytes:
    """The N×N grid at step ``t`` for several controllers side by side, each column with a colour bar.

    Columns: setpoint, output s, action a, error s - setpoint; one row per controller (same episode, same
    setpoints). Every column shares one colour scale, symmetric about 0, labelled with its unit.

    Parameters
    ----------
    setpoint : (N, N) the setpoint sp_t (plant output units).
    frames : {controller: {"s": (N, N), "a": (N, N), "error": (N, N)}}.
    """
    names = list(frames)
    cols = [("setpoint", "setpoint sp (plant output units)"), ("s", "output s (plant output units)"),
            ("a", "action a (actuator units, in [-1, 1])"), ("error", "error s - sp (plant output units)")]
    fig, axes = plt.subplots(len(names), len(cols), figsize=(2.3 * len(cols), 2.0 * len(names) + 0.6), squeeze=False)
    for c, (key, label) in enumerate(cols):
        stack = np.stack([np.asarray(setpoint if key == "setpoint" else frames[n][key], float) for n in names])
        lim = 1.0 if key == "a" else (float(np.max(np.abs(stack))) or 1.0)
        for r, name in enumerate(names):
            ax = axes[r, c]
            im = ax.imshow(stack[r], vmin=-lim, vmax=lim, cmap="RdBu_r")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(key if key != "error" else "error s - sp", fontsize=8)
            if c == 0:
                ax.set_ylabel(name, fontsize=8)
        cb = fig.colorbar(im, ax=list(axes[:, c]), orientation="horizontal", fraction=0.05, pad=0.04)
        cb.set_label(label, fontsize=7)
        cb.ax.tick_params(labelsize=6)
    fig.suptitle(f"grid at step t = {t}", fontsize=9)
    return _to_png(fig)
