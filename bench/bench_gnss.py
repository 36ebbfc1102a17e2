"""GNSS/INS georeferencing on a geometric flight (issue 18; docs/georeferencing.md).

Simulates a flight (`ObservationConfig(frames, seed)`: 14 Hz frame sets) with GNSS fixes of
2 / 4 cm at 10 Hz, INS attitudes and a share of outliers, reconstructs it with the default
`gnss:` priors, then runs mvba's batch and (with --ceres) the Ceres batch with the workspace's
priors. Prints, against the truth in ENU without any alignment (keyframes): position and
rotation errors, the batches' a-posteriori sigma and error / sigma (honest: ~1), and each
keyframe's combined priors against the truth (z = error / stated sigma per axis), and when
the incremental solver moved the map into ENU (its robust rigid alignment's rotation sigma).
With --rigid also the rigid alignments of `mvba georeference` (and `--adjust`) on the same
flight reconstructed without priors, with the fixes + INS and the fixes alone: every frame set
against the truth, the epochs (or frame sets) used and rejected, the stated rotation sigma.

    $PY bench/bench_gnss.py [--frames 1800] [--seed 1] [--outliers 0.05] [--ceres] [--rigid]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def simulate(out: Path, frames: int, seed: int, outliers: float, sigma_att_deg: float):
    from mvba.synthetic.gnss import GnssSpec, gnss_csv, simulate_gnss
    from mvba.synthetic.observations import ObservationConfig, simulate_observations
    from mvba.synthetic.trajectories import make_trajectory

    cfg = ObservationConfig(frames=frames, seed=seed)
    paths = simulate_observations(cfg).write(out / "seq")
    traj = make_trajectory(cfg.trajectory, cfg.frames, cfg.rate_hz)
    spec = GnssSpec(enabled=True, attitude=True, outlier_fraction=outliers,
                    sigma_attitude_deg=sigma_att_deg)
    fx = simulate_gnss(spec, traj.world_from_rig_at, float(traj.timestamps[0]),
                       float(traj.timestamps[-1]), np.random.default_rng(seed + 1))
    (out / "gnss.csv").write_text(gnss_csv(spec, fx))
    return paths


class Truth:
    """The truth moved into the model's ENU frame (both rigid to ECEF)."""

    def __init__(self, model, groundtruth: Path):
        from mvba.evaluation.alignment import umeyama
        from mvba.geo import LocalTangentFrame
        from mvba.io.tum import read_tum
        from mvba.synthetic.gnss import GnssSpec

        o = model.meta["enu_origin"]
        self.model_frame = LocalTangentFrame(o["lat_deg"], o["lon_deg"], o["height_m"])
        self.truth_frame = LocalTangentFrame(*GnssSpec().origin)
        probe = np.array([[0.0, 0, 0], [100, 0, 0], [0, 100, 0], [0, 0, 100]])
        self.T = umeyama(probe, self.model_frame.enu_from_crs(
            self.truth_frame.crs_from_enu(probe)), with_scale=False)
        gt = read_tum(groundtruth)
        idx = np.clip(np.searchsorted(gt.timestamps, model.timestamps - 1e-5), 0, len(gt) - 1)
        self.world_from_rig_R = gt.world_from_rig_R[idx]
        self.centres = gt.positions[idx]
        self.R = np.swapaxes(self.world_from_rig_R, 1, 2)
        self.t = -np.einsum("fab,fb->fa", self.R, self.centres)

    def errors(self, kf, R, t, cov=None) -> str:
        from mvba.geo.batch import absolute_errors

        e = absolute_errors(self.model_frame, self.truth_frame, R, t, self.R[kf], self.t[kf])
        s = (f"{100 * e['position_rms_m']:.3f} cm RMS (max {100 * e['position_max_m']:.2f}), "
             f"{e['rotation_rms_deg']:.4f} deg RMS (max {e['rotation_max_deg']:.4f})")
        if cov is not None:
            sp = np.sqrt(np.trace(cov[:, 3:, 3:], axis1=1, axis2=2))
            sa = np.degrees(np.sqrt(np.trace(cov[:, :3, :3], axis1=1, axis2=2)))
            s += (f"; sigma median {100 * np.nanmedian(sp):.3f} cm, {np.nanmedian(sa):.4f} deg;"
                  f" error / sigma {e['position_rms_m'] / np.nanmedian(sp):.2f} / "
                  f"{e['rotation_rms_deg'] / np.nanmedian(sa):.2f}")
        return s

    def prior_z(self, model, antenna) -> str:
        """The batches' combined per-keyframe priors against the truth."""
        from mvba.geo.batch import batch_gnss_priors
        from mvba.geometry import so3_log

        pri = batch_gnss_priors(model, model.keyframes, 1.0)
        enu_from_rig = self.T.R @ self.world_from_rig_R
        ea = np.array([so3_log(enu_from_rig[k].T @ m) for k, (m, _) in pri.attitudes.items()])
        sa = np.array([s for _, s in pri.attitudes.values()])
        ant = self.T.apply(self.centres + np.einsum("fij,j->fi", self.world_from_rig_R, antenna))
        ep = np.array([g - ant[k] for k, (g, _) in pri.fixes.items()])
        sp = np.array([s for _, s in pri.fixes.values()])
        att_err = np.degrees(np.sqrt(np.mean(ea ** 2, 0))).round(4).tolist()
        fix_err = (100 * np.sqrt(np.mean(ep ** 2, 0))).round(3).tolist()
        fix_z = np.sqrt(np.mean(ep ** 2 / sp ** 2, 0)).round(2).tolist()
        return (f"attitude priors: error per axis RMS {att_err} deg, sigma "
                f"{np.degrees(np.median(sa)):.4f} deg, z RMS "
                f"{np.sqrt(np.mean(ea ** 2 / sa[:, None] ** 2)):.2f}\n"
                f"  fix priors: error per axis RMS {fix_err} cm, z RMS per axis {fix_z}; "
                f"{pri.fixes_used} fixes / {pri.attitudes_used} attitudes used, "
                f"{len(pri.fixes_rejected)} / {len(pri.attitudes_rejected)} rejected")


def rigid(out: Path, paths, antenna) -> None:
    """`mvba georeference` (rigid, then --adjust) of the flight reconstructed without priors,
    with the fixes + INS and with the fixes alone; every registered frame set against the
    truth in ENU without any alignment to it."""
    from mvba.geo.stage import georeference
    from mvba.geometry import so3_log
    from mvba.model import SparseModel
    from mvba.reconstruction import ReconstructConfig, reconstruct

    t0 = time.perf_counter()
    ws0 = reconstruct(ReconstructConfig(plots=False), paths["tracks"], paths["rig"],
                      out / "ws_plain")
    print(f"without priors: reconstructed in {time.perf_counter() - t0:.1f} s")
    lines = (out / "gnss.csv").read_text().splitlines()
    pos_only = [ln if ln.startswith("#") else ",".join(ln.split(",")[:7]) for ln in lines
                if not ln.startswith("# attitude")]
    (out / "gnss_positions.csv").write_text("\n".join(pos_only) + "\n")
    for name, csv in (("positions + INS", "gnss.csv"), ("positions", "gnss_positions.csv")):
        for adjust in (False, True):
            t1 = time.perf_counter()
            res = georeference(ws0, out / csv, out / "geo", antenna, overwrite=True,
                               adjust=adjust)
            rep = json.loads((out / "geo" / "georeference.json").read_text())
            m = SparseModel.load(out / "geo")
            reg = np.flatnonzero(m.registered)
            truth = Truth(m, paths["groundtruth"])
            e = so3_log(np.einsum("fba,fbc->fac", truth.R[reg], m.rig_from_world_R[reg]))
            common = np.degrees(np.linalg.norm(e.mean(axis=0)))
            err = truth.errors(reg, m.rig_from_world_R[reg], m.rig_from_world_t[reg])
            print(f"  georeference{' --adjust' if adjust else ''}, {name} "
                  f"({time.perf_counter() - t1:.1f} s): {err};"
                  f" common rotation error {common:.4f} deg; {res.fixes_used} used, "
                  f"{res.outliers} rejected, residual RMS {100 * res.rms_m:.2f} cm, stated "
                  f"rotation sigma {rep['rotation_sigma_deg']:.4f} deg, INS used "
                  f"{rep['ins_attitudes_used']}, rejected {rep['ins_attitude_outliers']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=1800)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--outliers", type=float, default=0.05, help="share of outlier epochs")
    ap.add_argument("--sigma-att", type=float, default=0.05, help="INS sigma per axis (deg)")
    ap.add_argument("--ceres", action="store_true", help="also the Ceres batch")
    ap.add_argument("--rigid", action="store_true",
                    help="also mvba georeference (rigid, --adjust) of a reconstruction "
                         "without priors")
    ap.add_argument("--work", type=Path, default=None, help="folder (default: a temporary one)")
    a = ap.parse_args()
    from mvba.ba.colmap_batch import CeresBatchConfig, run_ceres_batch
    from mvba.compare import mvba_batch
    from mvba.geo.incremental import GnssPriorConfig
    from mvba.model import SparseModel
    from mvba.reconstruction import ReconstructConfig, reconstruct

    with tempfile.TemporaryDirectory() as tmp:
        out = a.work or Path(tmp)
        antenna = np.array([0.0, 0.0, 0.1])
        t0 = time.perf_counter()
        paths = simulate(out, a.frames, a.seed, a.outliers, a.sigma_att)
        g = GnssPriorConfig(path=str(out / "gnss.csv"), antenna_in_rig=antenna.tolist())
        t1 = time.perf_counter()
        ws = reconstruct(ReconstructConfig(gnss=g, plots=False), paths["tracks"], paths["rig"],
                         out / "ws")
        t2 = time.perf_counter()
        model = SparseModel.load(ws)
        kf = model.keyframes
        truth = Truth(model, paths["groundtruth"])
        print(f"flight: {a.frames} frame sets, {len(kf)} keyframes, GNSS 10 Hz 2 / 4 cm, INS "
              f"{a.sigma_att} deg, {100 * a.outliers:.0f} % outliers (seed {a.seed}); simulated "
              f"in {t1 - t0:.1f} s, reconstructed in {t2 - t1:.1f} s")
        print("incremental:", truth.errors(kf, model.rig_from_world_R[kf],
                                           model.rig_from_world_t[kf]))
        print(" ", truth.prior_z(model, antenna))
        gp = json.loads((ws / "report.json").read_text()).get("gnss_priors") or {}
        print(f"  moved into ENU after {gp.get('georeferenced_after_keyframes')} keyframes, "
              f"alignment rotation sigma {gp.get('alignment_rotation_sigma_deg', float('nan')):.4f}"
              " deg")
        t3 = time.perf_counter()
        mb = mvba_batch(model)
        print(f"mvba batch ({time.perf_counter() - t3:.1f} s):",
              truth.errors(kf, mb["R"], mb["t"], mb["pose_cov"]))
        if a.ceres:
            t4 = time.perf_counter()
            res = run_ceres_batch(model, CeresBatchConfig())
            m = res.model
            print(f"Ceres batch ({time.perf_counter() - t4:.1f} s):",
                  truth.errors(kf, m.rig_from_world_R[kf], m.rig_from_world_t[kf],
                               res.pose_cov[kf]))
        if a.rigid:
            rigid(out, paths, antenna)
        print("targets (issue 18): positions <= 2 cm RMS, orientation <= 0.01 deg; error / "
              "sigma ~1 (honest)")


if __name__ == "__main__":
    main()
