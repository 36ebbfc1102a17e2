"""PNG plots of the comparisons (matplotlib, Agg backend, written atomically)."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

__all__ = ["plot_deviations", "plot_trajectories", "plot_calibration", "plot_timings"]

_COLOURS = {"incremental": "tab:blue", "mvba_batch": "tab:green", "ceres_batch": "tab:red",
            "pycolmap_reference": "tab:purple", "ground_truth": "black"}


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path: Path) -> Path:
    from mvba.io.atomic import atomic_write_bytes

    plt = _plt()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def plot_deviations(path: Path, keyframes: np.ndarray, devs: dict[str, dict],
                    title: str = "incremental minus batch, per keyframe (cf. paper Fig. 19)"
                    ) -> Path:
    """Four panels (dx, dy, dz in mm; rotation angle in mgon) of incremental - batch per
    keyframe for each batch solution, with the +-sigma band of each batch's covariance."""
    plt = _plt()
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    rows = [("dx", "sigma_x", 1e3, "x (mm)"), ("dy", "sigma_y", 1e3, "y (mm)"),
            ("dz", "sigma_z", 1e3, "z (mm)"), ("angle_gon", "sigma_angle_gon", 1e3,
                                               "rotation angle (mgon)")]
    k = np.arange(len(keyframes))
    for name, dev in devs.items():
        col = _COLOURS.get(name, None)
        for ax, (key, skey, f, label) in zip(axes, rows):
            v = np.asarray(dev[key], float) * f
            ax.plot(k, v, ".-", color=col, ms=3, lw=1, label=name.replace("_", " "))
            if skey in dev:
                s = np.asarray(dev[skey], float) * f
                lo = -s if key != "angle_gon" else np.zeros_like(s)
                ax.fill_between(k, lo, s, color=col, alpha=0.12, lw=0)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper left")
    axes[0].set_title(title + "; shaded: +-1 sigma of the batch")
    axes[-1].set_xlabel("keyframe")
    fig.tight_layout()
    return _save(fig, path)


def plot_trajectories(path: Path, tracks: dict[str, np.ndarray],
                      title: str = "rig trajectories (top view)") -> Path:
    """Top view (x, y) and height over frame index of every trajectory (N, 3) given."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for name, c in tracks.items():
        c = np.asarray(c, float)
        ok = np.all(np.isfinite(c), axis=1)
        col = _COLOURS.get(name, None)
        style = "-" if name != "ground_truth" else "-"
        lw = 2.5 if name == "ground_truth" else 1.2
        alpha = 0.35 if name == "ground_truth" else 0.9
        axes[0].plot(c[ok, 0], c[ok, 1], style, color=col, lw=lw, alpha=alpha,
                     label=name.replace("_", " "))
        axes[1].plot(np.flatnonzero(ok), c[ok, 2], style, color=col, lw=lw, alpha=alpha)
    axes[0].set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    axes[0].axis("equal")
    axes[0].legend(fontsize=8)
    axes[0].set_title(title)
    axes[1].set_xlabel("frame set")
    axes[1].set_ylabel("z (m)")
    axes[1].grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def plot_calibration(path: Path, changes: list[dict]) -> Path:
    """Change of every intrinsic parameter made by the calibrating BA, in units of its sigma."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 4))
    x0 = 0
    ticks, labels = [], []
    for ch in changes:
        z = [v if v is not None else np.nan for v in ch["change_over_sigma"]]
        n = len(z)
        xs = np.arange(x0, x0 + n)
        ax.bar(xs, z, color="tab:red", alpha=0.7)
        ticks += list(xs)
        labels += [f"{ch['camera']}\n{p}" for p in ch["params"]]
        x0 += n + 1
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(ticks)
    ax.set_xticklabels(labels, fontsize=6)
    ax.set_ylabel("change / sigma")
    ax.set_title("intrinsics: change made by the calibrating Ceres batch BA, in sigmas")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return _save(fig, path)


def plot_timings(path: Path, timings: dict[str, float]) -> Path:
    """Horizontal bars of stage run times (s)."""
    plt = _plt()
    items = [(k, v) for k, v in timings.items() if v is not None]
    fig, ax = plt.subplots(figsize=(8, 0.45 * len(items) + 1.2))
    ax.barh([k for k, _ in items], [v for _, v in items], color="tab:gray")
    for i, (_, v) in enumerate(items):
        ax.text(v, i, f" {v:.2f} s", va="center", fontsize=8)
    ax.set_xlabel("seconds")
    ax.set_title("run times")
    ax.invert_yaxis()
    fig.tight_layout()
    return _save(fig, path)
