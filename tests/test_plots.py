"""The comparison plots (mvba.evaluation.plots): every figure names its frame, units and
source; timings split totals into parts; calibration ticks one parameter each."""
from __future__ import annotations

import numpy as np
import pytest

from mvba.evaluation import plots as P


@pytest.fixture
def captured(monkeypatch, tmp_path):
    """Each figure's texts (titles, axis labels, tick labels, figure texts) instead of a PNG."""
    figs = []

    def keep(fig, path):
        texts = [t.get_text() for t in fig.findobj(lambda a: hasattr(a, "get_text"))]
        ticks = [t.get_text() for t in fig.axes[0].get_xticklabels()]
        figs.append((" | ".join(t for t in texts if t), ticks))
        fig.savefig(tmp_path / "x.png")
        assert (tmp_path / "x.png").read_bytes()[:4] == b"\x89PNG"
        return path

    monkeypatch.setattr(P, "_save", keep)
    return figs


TIMINGS = {"track_s": 12.0, "reconstruct_s": 3.0, "ceres_batch_handover_s": 0.3,
           "ceres_batch_solve_s": 1.5, "ceres_batch_covariance_s": 0.1,
           "ceres_batch_total_s": 2.0, "mvba_batch_s": 0.8, "compare_total_s": 3.3}


def test_timing_bars_split_totals_into_parts():
    bars = dict(P.timing_bars(TIMINGS))
    assert list(bars) == ["track", "reconstruct", "compare-batch"]
    parts = dict(bars["compare-batch"])
    assert sum(parts.values()) == pytest.approx(3.3)                 # the stage's total
    assert parts["Ceres batch: Ceres solve"] == 1.5
    assert parts["Ceres batch: other"] == pytest.approx(0.1)         # total - its parts
    assert parts["evaluation, plots, files"] == pytest.approx(3.3 - 2.0 - 0.8)
    assert not any(k.endswith("_s") or "total" in k for k in parts)  # names, no raw keys


def test_figures_name_frame_units_and_source(captured, tmp_path):
    kf = np.array([0, 7, 14])
    dev = {k: np.array([0.0, 1e-3, 2e-3]) for k in ("dx", "dy", "dz", "angle_gon")}
    dev.update({k: np.full(3, 1e-3) for k in ("sigma_x", "sigma_y", "sigma_z",
                                               "sigma_angle_gon")})
    P.plot_deviations(tmp_path / "d.png", kf, {"ceres_batch": dev})
    c = np.c_[np.linspace(0, 5, 20), np.zeros(20), np.zeros(20)]
    batch = np.where(np.isin(np.arange(20), [0, 7, 14])[:, None], c + 0.01, np.nan)
    P.plot_trajectories(tmp_path / "t.png", {"ground_truth": c, "incremental": c + 0.002,
                                             "ceres_batch": batch},
                        frame="groundtruth.txt's world frame")
    P.plot_calibration(tmp_path / "c.png", [
        {"camera": f"cam{i}", "params": ["fx", "fy", "cx", "cy"],
         "change_over_sigma": [0.1, -0.2, None, 0.3]} for i in range(2)])
    P.plot_timings(tmp_path / "s.png", TIMINGS)
    (dev_t, _), (traj_t, _), (cal_t, cal_ticks), (tim_t, _) = captured
    assert "Schneider, Läbe & Förstner 2013" in dev_t and "paper" not in dev_t
    assert "(mgon)" in dev_t and "(mdeg)" in dev_t and "world frame" in dev_t
    assert "groundtruth.txt's world frame" in traj_t and "position difference from " \
        "ground truth per frame set" in traj_t and "(cm)" in traj_t and "x (m)" in traj_t
    # one parameter per tick, the camera once per group (no "cam0\nfx" tick labels)
    assert cal_ticks == ["fx", "fy", "cx", "cy"] * 2
    assert "cam0" in cal_t and "cam1" in cal_t
    assert "Ceres batch: Ceres solve (1.50 s)" in tim_t and "ceres_batch" not in tim_t
    for t in (dev_t, traj_t, cal_t, tim_t):
        assert "source: comparison.json" in t, t
