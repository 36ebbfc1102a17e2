"""PNG plots of the comparisons (matplotlib, Agg backend, written atomically).

Every figure states its frame, units and source file in its title or a footer; rotations are in
gon with degrees beside them (400 gon = 360 deg). "The paper" is Schneider, Läbe & Förstner
(2013), "Incremental real-time bundle adjustment for multi-camera systems with points at
infinity", ISPRS Archives XL-1/W2 (UAV-g 2013).
"""
from __future__ import annotations

import io
import textwrap
from pathlib import Path

import numpy as np

__all__ = [
    "plot_calibration",
    "plot_deviations",
    "plot_timings",
    "plot_trajectories",
    "timing_bars",
]

PAPER = "Schneider, Läbe & Förstner 2013 (ISPRS UAV-g)"
DEG_PER_GON = 0.9
_STYLES = {"ground_truth": {"ls": "-", "lw": 4.0, "alpha": 0.3, "marker": None},
           "incremental": {"ls": "-", "lw": 1.4, "alpha": 0.95, "marker": None},
           "ceres_batch": {"ls": "--", "lw": 1.2, "alpha": 0.95, "marker": "o"},
           "mvba_batch": {"ls": ":", "lw": 1.6, "alpha": 0.95, "marker": "s"},
           "pycolmap_reference": {"ls": "-.", "lw": 1.2, "alpha": 0.9, "marker": "^"}}
_COLOURS = {"incremental": "tab:blue", "mvba_batch": "tab:green", "ceres_batch": "tab:red",
            "pycolmap_reference": "tab:purple", "ground_truth": "black"}


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _footer(fig, text: str) -> None:
    """Small grey line at the bottom of `fig` (source, frame, units)."""
    fig.text(0.005, 0.005, text, fontsize=7, color="0.35", ha="left", va="bottom")


def _label(name: str) -> str:
    return {"ceres_batch": "Ceres batch (calibrating)", "mvba_batch": "mvba batch (rig fixed)",
            "pycolmap_reference": "pycolmap reference (SIFT)", "ground_truth": "ground truth",
            "incremental": "incremental (mvba)"}.get(name, name.replace("_", " "))


def _save(fig, path: Path) -> Path:
    from mvba.io.atomic import atomic_write_bytes

    plt = _plt()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def plot_deviations(path: Path, keyframes: np.ndarray, devs: dict[str, dict],
                    title: str = f"incremental minus batch per keyframe (cf. {PAPER}, Fig. 19)",
                    frame: str = "workspace world frame (rig frame of the first keyframe)",
                    source: str = "comparison.json: incremental_vs_batch") -> Path:
    """Four panels (dx, dy, dz in mm; rotation angle in mgon, mdeg beside) of incremental -
    batch per keyframe for each batch solution, with the +-sigma band of each batch's
    covariance."""
    plt = _plt()
    fig, axes = plt.subplots(4, 1, figsize=(9, 9.4), sharex=True)
    rows = [("dx", "sigma_x", 1e3, "dx (mm)"), ("dy", "sigma_y", 1e3, "dy (mm)"),
            ("dz", "sigma_z", 1e3, "dz (mm)"), ("angle_gon", "sigma_angle_gon", 1e3,
                                               "rotation angle (mgon)")]
    k = np.arange(len(keyframes))
    for name, dev in devs.items():
        col = _COLOURS.get(name, None)
        st = _STYLES.get(name, {})
        for ax, (key, skey, f, label) in zip(axes, rows):
            v = np.asarray(dev[key], float) * f
            ax.plot(k, v, color=col, ls=st.get("ls", "-"), marker=st.get("marker") or ".",
                    ms=4, lw=1, label=_label(name))
            if skey in dev:
                s = np.asarray(dev[skey], float) * f
                lo = -s if key != "angle_gon" else np.zeros_like(s)
                ax.fill_between(k, lo, s, color=col, alpha=0.12, lw=0)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
    sec = axes[-1].secondary_yaxis("right", functions=(lambda g: DEG_PER_GON * g,
                                                       lambda d: d / DEG_PER_GON))
    sec.set_ylabel("rotation angle (mdeg)")
    axes[0].legend(fontsize=8, loc="upper left")
    axes[0].set_title(f"{title}\nrig centre in the {frame}; shaded: +-1 sigma of the batch",
                      fontsize=10)
    axes[-1].set_xlabel("keyframe")
    axes[-1].set_xticks(k, [f"{i}\n(f{int(f)})" for i, f in enumerate(keyframes)]
                        if len(k) <= 30 else None)
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    _footer(fig, f"source: {source}; sign: incremental minus batch; 400 gon = 360 deg")
    return _save(fig, path)


def plot_trajectories(path: Path, tracks: dict[str, np.ndarray],
                      title: str = "rig trajectories, top view",
                      frame: str = "workspace world frame (rig frame of the first keyframe)",
                      source: str = "comparison.json and the workspaces' models") -> Path:
    """Top view (x, y in m) of every trajectory (N, 3) given, all in one world `frame`, and
    each one's distance per frame set from the ground truth (without one: from the
    incremental solution), in cm. Batch solutions exist at keyframes only (markers)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.4))
    ref_name = "ground_truth" if "ground_truth" in tracks else "incremental"
    ref = np.asarray(tracks.get(ref_name, np.zeros((0, 3))), float)
    for name, c in tracks.items():
        c = np.asarray(c, float)
        ok = np.all(np.isfinite(c), axis=1)
        col = _COLOURS.get(name, None)
        st = _STYLES.get(name, {})
        sparse = ok.sum() < 0.5 * len(c)            # keyframes only: markers and a line
        axes[0].plot(c[ok, 0], c[ok, 1], color=col, ls=st.get("ls", "-"), lw=st.get("lw", 1.2),
                     alpha=st.get("alpha", 0.9), marker=st.get("marker") if sparse else None,
                     ms=5, mfc="none", label=_label(name))
        if name == ref_name or len(ref) != len(c):
            continue
        both = ok & np.all(np.isfinite(ref), axis=1)
        d = 100 * np.linalg.norm(c[both] - ref[both], axis=1)
        axes[1].plot(np.flatnonzero(both), d, color=col, ls=st.get("ls", "-"),
                     marker=st.get("marker") or ".", ms=5 if sparse else 2, mfc="none",
                     lw=1.2, label=_label(name))
    axes[0].set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    axes[0].axis("equal")
    axes[0].grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[0].set_title(f"{title}\n" + textwrap.fill(frame, 64), fontsize=9)
    axes[1].set_xlabel("frame set")
    axes[1].set_ylabel(f"distance from {_label(ref_name)} (cm)")
    axes[1].set_title(f"position difference from {_label(ref_name)} per frame set", fontsize=10)
    axes[1].grid(alpha=0.3)
    if axes[1].lines:
        axes[1].legend(fontsize=8)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    _footer(fig, f"source: {source}; positions in m, differences in cm")
    return _save(fig, path)


def plot_calibration(path: Path, changes: list[dict],
                     source: str = "comparison.json: calibration_changes") -> Path:
    """Change of every intrinsic parameter made by the calibrating BA, in units of the
    calibration's sigma; one group of bars per camera."""
    plt = _plt()
    n_all = sum(len(ch["params"]) for ch in changes)
    fig, ax = plt.subplots(figsize=(max(8.0, 0.32 * n_all + 2), 4.4))
    x0 = 0
    ticks, labels = [], []
    for ch in changes:
        z = np.array([v if v is not None else np.nan for v in ch["change_over_sigma"]], float)
        xs = np.arange(x0, x0 + len(z))
        ax.bar(xs, z, color="tab:red", alpha=0.7)
        ticks += list(xs)
        labels += list(ch["params"])
        ax.text(xs.mean(), -0.13, ch["camera"], transform=ax.get_xaxis_transform(),
                ha="center", va="top", fontsize=9, fontweight="bold")
        if x0:
            ax.axvline(x0 - 1, color="0.7", lw=0.8)
        x0 += len(z) + 1
    for lim in (-1, 1):
        ax.axhline(lim, color="0.5", lw=0.8, ls="--")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(ticks)
    ax.set_xticklabels(labels, fontsize=8, rotation=90)
    ax.set_ylabel("change / sigma of the calibration")
    ax.set_title("intrinsics: change made by the calibrating Ceres batch BA, in sigmas of the "
                 "calibration\n(dashed: +-1 sigma; within a few sigma the sequence agrees "
                 "with the calibration)", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    _footer(fig, f"source: {source}; parameters in each camera's model (pixels, mvba "
                 "convention); unitless ratio")
    return _save(fig, path)


_TIMING_PARTS = {"handover_s": "hand-over to COLMAP", "determinacy_s": "determinacy check",
                 "solve_s": "Ceres solve", "gauss_newton_s": "far points (Gauss-Newton)",
                 "read_back_s": "read back", "covariance_s": "covariance"}


def timing_bars(timings: dict[str, float]) -> list[tuple[str, list[tuple[str, float]]]]:
    """[(stage, [(part, seconds), ...])]: the stages' times with each total split into its
    parts (the rest of a total as 'other'), so that no total stands beside its parts."""
    t = {k: float(v) for k, v in timings.items() if v is not None}
    bars = [(name, [(name, t[key])]) for key, name in (("track_s", "track"),
                                                       ("reconstruct_s", "reconstruct"))
            if key in t]
    parts: list[tuple[str, float]] = []
    for prefix, label in (("ceres_batch_", "Ceres batch"), ("reference_", "pycolmap reference")):
        sub = [(f"{label}: {_TIMING_PARTS.get(k[len(prefix):], k[len(prefix):-2])}", v)
               for k, v in t.items() if k.startswith(prefix) and k != f"{prefix}total_s"]
        total = t.get(f"{prefix}total_s", sum(v for _, v in sub))
        rest = total - sum(v for _, v in sub)
        parts += sub + ([(f"{label}: other", rest)] if rest > 1e-3 else [])
    if "mvba_batch_s" in t:
        parts.append(("mvba batch", t["mvba_batch_s"]))
    if "compare_total_s" in t:
        rest = t["compare_total_s"] - sum(v for _, v in parts)
        parts.append(("evaluation, plots, files", max(rest, 0.0)))
    if parts:
        bars.append(("compare-batch", parts))
    return bars


def plot_timings(path: Path, timings: dict[str, float],
                 source: str = "comparison.json: timings_s") -> Path:
    """Horizontal bars of the stages' wall-clock times (s); compare-batch stacked by part."""
    plt = _plt()
    bars = timing_bars(timings)
    fig, ax = plt.subplots(figsize=(9, 0.7 * len(bars) + 2.6))
    cmap = plt.get_cmap("tab20")
    k = 0
    for i, (_, parts) in enumerate(bars):
        left = 0.0
        for name, v in parts:
            single = len(parts) == 1
            ax.barh(i, v, left=left, color="tab:gray" if single else cmap(k % 20),
                    label=None if single else f"{name} ({v:.2f} s)")
            k += 0 if single else 1
            left += v
        ax.text(left, i, f" {left:.2f} s", va="center", fontsize=8)
    ax.set_yticks(range(len(bars)), [b[0] for b in bars])
    ax.set_xlabel("wall-clock time (s)")
    ax.set_title("run time per stage (compare-batch split into its parts)", fontsize=10)
    ax.invert_yaxis()
    if k:
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    _footer(fig, f"source: {source}")
    return _save(fig, path)
