"""mvba's trajectory errors against evo's own (issue 16 item 7): report.json's `evaluation.evo`
is what `evo_ape` / `evo_rpe` print for trajectory.txt and groundtruth.txt, and compare-batch's
ATE / RPE (`mvba.evaluation.metrics.ate`, `rpe`) equal evo's APE translation / RPE."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mvba.evaluation.metrics import ate, centres, evo_errors, evo_trajectory, rpe
from mvba.geometry import so3_exp


def _random_path(rng, n=60):
    """rig_from_world (n,3,3), (n,3) of a wiggly 20 m path, and a noisy, moved, scaled copy."""
    R_wr = np.stack([so3_exp(np.array([0.1 * np.sin(k / 5), 0.05 * k / n, 0.3 * k / n]))
                     for k in range(n)])
    c = np.c_[np.linspace(0, 20, n), np.sin(np.linspace(0, 3, n)), 0.1 * rng.normal(size=n)]
    R_rw = np.swapaxes(R_wr, 1, 2)
    t_rw = -np.einsum("kij,kj->ki", R_rw, c)
    G = so3_exp(rng.normal(size=3))
    s = 1.3
    dR = np.stack([so3_exp(1e-3 * rng.normal(size=3)) for _ in range(n)])
    R_wr_e = G @ (R_wr @ dR)
    c_e = s * (c + 0.01 * rng.normal(size=(n, 3))) @ G.T + np.array([3.0, -1.0, 2.0])
    R_rw_e = np.swapaxes(R_wr_e, 1, 2)
    t_rw_e = -np.einsum("kij,kj->ki", R_rw_e, c_e)
    return (R_rw, t_rw), (R_rw_e, t_rw_e)


@pytest.mark.parametrize("seed", range(5))
def test_mvba_ate_and_rpe_equal_evos(seed):
    rng = np.random.default_rng(seed)
    (R, t), (Re, te) = _random_path(rng)
    ts = np.arange(len(R)) * 0.1
    ref, est = evo_trajectory(ts, R, t), evo_trajectory(ts, Re, te)
    for align, scale in (("se3", False), ("sim3", True)):
        ev = evo_errors(est, ref, correct_scale=scale)
        a = ate(centres(Re, te), centres(R, t), align)
        for k in ("rmse", "mean", "median", "max"):
            assert a[k] == pytest.approx(ev["ape"]["trans_m"][k], rel=1e-9), (align, k)
        r = rpe(Re, te, R, t, delta=1, scale=a["scale"] if scale else 1.0)
        for k in ("rmse", "mean", "median", "max"):
            assert r["translation"][k] == pytest.approx(ev["rpe"]["trans_m"][k], rel=1e-6)
            assert r["rotation_deg"][k] == pytest.approx(ev["rpe"]["angle_deg"][k], rel=1e-6)
    # the angle evo reports after the position alignment is not mvba's orientation-aligned
    # one: here the rotation noise is 1e-3 rad per pose, evo's APE angle holds the alignment's
    assert ev["ape"]["angle_deg"]["rmse"] > 0.0


def _tum(path: Path, ts, R_rw, t_rw):
    from mvba.io.tum import Trajectory, write_tum

    write_tum(path, Trajectory.from_rig_from_world(ts, R_rw, t_rw))
    return path


def _cli_stats(args) -> dict:
    exe = Path(sys.executable).parent / args[0]
    out = subprocess.run([str(exe), *args[1:]], capture_output=True, text=True, check=True)
    stats = {}
    for line in out.stdout.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[0] in ("rmse", "mean", "median", "max"):
            stats[parts[0]] = float(parts[1])
    return stats


@pytest.mark.slow
def test_evo_errors_equal_the_evo_commands(tmp_path):
    """The commands `evo_errors` names, run on the TUM files, print its numbers."""
    (R, t), (Re, te) = _random_path(np.random.default_rng(7))
    ts = 1000.0 + np.arange(len(R)) / 14.0
    gt, est = _tum(tmp_path / "gt.txt", ts, R, t), _tum(tmp_path / "est.txt", ts, Re, te)
    ev = evo_errors(est, gt)
    for cmd, (block, key) in zip(ev["commands"], [("ape", "trans_m"), ("ape", "angle_deg"),
                                                  ("rpe", "trans_m"), ("rpe", "angle_deg")]):
        args = cmd.replace("GT", str(gt)).replace("EST", str(est)).split()
        got = _cli_stats(args)
        for k, v in got.items():
            assert ev[block][key][k] == pytest.approx(v, rel=1e-5, abs=1e-6), (cmd, k)
        assert len(got) == 4, cmd


def test_report_evo_block_is_evo_on_the_written_files(tmp_path):
    """report.json's evaluation.evo = evo on trajectory.txt and groundtruth.txt (what a user
    computes); its APE translation is report.json's ATE (same Umeyama SE(3) alignment)."""
    import json

    from mvba.reconstruction import reconstruct
    from mvba.synthetic.observations import ObservationConfig, simulate_observations

    seq = simulate_observations(ObservationConfig(frames=60, seed=9))
    paths = seq.write(tmp_path / "seq")
    out = reconstruct(None, paths["tracks"], paths["rig"], tmp_path / "ws",
                      groundtruth=paths["groundtruth"])
    ev = json.loads((out / "report.json").read_text())["evaluation"]
    files = evo_errors(out / "trajectory.txt", paths["groundtruth"])
    assert ev["evo"]["status"] == "ok" and ev["evo"]["pairs"] == ev["frames"] == 60
    for block in ("ape", "rpe"):
        for key in ("trans_m", "angle_deg"):
            for k, v in files[block][key].items():     # trajectory.txt: 9 significant digits
                assert ev["evo"][block][key][k] == pytest.approx(v, rel=1e-5, abs=1e-9)
    assert ev["evo"]["ape"]["trans_m"]["rmse"] == pytest.approx(ev["ate_rmse_m"], rel=1e-6)
    assert ev["evo"]["ape"]["trans_m"]["max"] == pytest.approx(ev["ate_max_m"], rel=1e-6)
