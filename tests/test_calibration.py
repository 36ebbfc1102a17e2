"""Calibration library: targets, ray residual and its Jacobians, ray DLT, rig initialisation,
the calibrating bundle adjustment on synthetic corner observations (no images), detection
labelling on drawn boards."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mvba.calibration.bundle import CalibratingBA, Observations, RigState
from mvba.calibration.config import CalibrationConfig
from mvba.calibration.detect import canonical_chessboard
from mvba.calibration.pipeline import calibrate_detections
from mvba.calibration.poses import (initial_rig, planar_pose_from_rays, reduced_residual,
                                    refine_poses, robust_average_pose, tangent_basis)
from mvba.calibration.synthetic import (fisheye_185, four_camera_rig, simulate_observations,
                                        stereo_rig)
from mvba.calibration.target import load_target, target_from_dict
from mvba.errors import ConfigError, EstimationError
from mvba.geometry import null_space, so3_exp, so3_log

CHESS = {"type": "chessboard", "inner_corners": [9, 6], "square_size": 0.12}
CHARUCO = {"type": "charuco", "squares": [7, 5], "square_size": 0.12, "marker_size": 0.09,
           "dictionary": "DICT_5X5_100"}


def rot_err_deg(Ra, Rb):
    return float(np.degrees(np.linalg.norm(so3_log(Ra @ Rb.T))))


# ---------------------------------------------------------------------------- targets
def test_target_files(tmp_path):
    p = tmp_path / "t.yaml"
    p.write_text("type: chessboard\ninner_corners: [9, 6]\nsquare_size: 0.12\n")
    t = load_target(p)
    assert t.num_corners == 54 and t.orientation_unique
    obj = t.object_points()
    assert obj.shape == (54, 3)
    np.testing.assert_allclose(obj[10], [0.12, 0.12, 0.0])     # id = j * nx + i
    c = target_from_dict(CHARUCO)
    assert c.object_points().shape == (24, 3) and c.squares == (7, 5)
    assert not target_from_dict({**CHESS, "inner_corners": [7, 7]}).orientation_unique
    # render-only keys of mvba simulate's target files are accepted
    target_from_dict({**CHESS, "margin": 1, "px_per_square": 40})
    # marker ids from first_marker (boards of a ChArUco room use disjoint ranges)
    assert list(c.marker_ids()) == list(range(17)) and c.num_markers == 17
    c2 = target_from_dict({**CHARUCO, "first_marker": 40})
    assert list(c2.charuco_board().getIds().ravel()) == list(range(40, 57))
    np.testing.assert_array_equal(c2.object_points(), c.object_points())


def test_charuco_target_files_are_valid(repo_root):
    """Every ChArUco file in configs/targets loads in both stages (calibrate, simulate) and its
    markers fit into its dictionary; the 10x7 board has as many corners as the 9x6 chessboard."""
    from mvba.synthetic.boards import load_target as load_render_target

    files = sorted((repo_root / "configs" / "targets").glob("charuco*.yaml"))
    assert {p.stem for p in files} >= {"charuco", "charuco_10x7", "charuco_12x9",
                                       "charuco_room0"}
    for p in files:
        t = load_target(p)
        load_render_target(p)
        assert t.type == "charuco" and 0.7 <= t.marker_size / t.square_size <= 0.75 or \
            p.stem == "charuco", p
    assert load_target(repo_root / "configs/targets/charuco_10x7.yaml").num_corners == 54


@pytest.mark.parametrize("data, message", [
    ({**CHESS, "squre_size": 0.1}, "unknown key 'squre_size'"),
    ({**CHESS, "inner_corners": [9]}, "'inner_corners' must be a pair of integers"),
    ({**CHESS, "square_size": -1}, "'square_size' must be a positive number"),
    ({"type": "circles"}, "'type' must be 'chessboard' or 'charuco'"),
    ({**CHARUCO, "dictionary": "DICT_FOO"}, "'dictionary' must name an OpenCV ArUco"),
    ({**CHARUCO, "marker_size": 0.2}, "'marker_size' (0.2) must be smaller"),
    ({**CHARUCO, "squares": [12, 12], "dictionary": "DICT_4X4_50"}, "needs 72 markers"),
    ({**CHARUCO, "first_marker": 90}, "needs ids 90..106, DICT_5X5_100 has only 100"),
    ({**CHARUCO, "first_marker": -1}, "'first_marker' must be an integer >= 0"),
])
def test_target_errors_name_the_key(data, message):
    with pytest.raises(ConfigError, match=None) as e:
        target_from_dict(data, source="board.yaml")
    assert message in str(e.value) and str(e.value).startswith("board.yaml: ")


def test_config_preset_matches_dataclass_defaults(repo_root):
    from mvba.config import load_config, to_dict

    cfg = load_config(CalibrationConfig, repo_root / "configs" / "calibrate.yaml")
    assert to_dict(cfg) == to_dict(CalibrationConfig())
    with pytest.raises(ConfigError, match="unknown config key 'modle'"):
        load_config(CalibrationConfig, {"modle": "EUCM"})
    with pytest.raises(ConfigError, match="'model' must be one of"):
        load_config(CalibrationConfig, {"model": "FISHEYE"})


# ---------------------------------------------------------------------------- ray residual
def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_reduced_residual_matches_geometry_and_finite_differences():
    rng = np.random.default_rng(0)
    # observed rays from the axis to 110 degrees off it, including the axis itself
    th = np.r_[0.0, 1e-9, rng.uniform(0, np.radians(110), 40), np.radians(100)]
    ph = rng.uniform(0, 2 * np.pi, len(th))
    u = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)
    d = 2.5 * u + 0.05 * rng.normal(size=u.shape)
    r, dr_dd, dr_du = reduced_residual(u, d)
    np.testing.assert_allclose(tangent_basis(u), null_space(u), atol=1e-15)
    np.testing.assert_allclose(r, np.einsum("nij,ni->nj", null_space(u), _unit(d)),
                               atol=1e-15)
    eps = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = eps
        num = (reduced_residual(u, d + e, False)[0]
               - reduced_residual(u, d - e, False)[0]) / (2 * eps)
        np.testing.assert_allclose(dr_dd[:, :, k], num, atol=1e-8)
    B = tangent_basis(u)
    for k in range(2):
        up, um = _unit(u + eps * B[:, :, k]), _unit(u - eps * B[:, :, k])
        num = (reduced_residual(up, d, False)[0] - reduced_residual(um, d, False)[0]) / (2 * eps)
        np.testing.assert_allclose(np.einsum("nij,nj->ni", dr_du, B[:, :, k]), num, atol=1e-8)
    # the residual is the reduced coordinate: small angles give |r| ~ angle
    turned = (so3_exp(np.array([1e-4, 0, 0])) @ u[0])[None]
    assert abs(np.linalg.norm(reduced_residual(u[:1], turned, False)[0]) - 1e-4) < 1e-10


def test_planar_pose_from_rays_beyond_90_degrees():
    t = target_from_dict(CHESS)
    obj = t.object_points()
    # a board beside the camera: every corner more than 90 degrees off the optical axis
    a = math.radians(112)
    z = np.array([math.sin(a), 0.0, math.cos(a)])            # board normal = viewing direction
    x = np.cross([0.0, 1.0, 0.0], z)
    R = so3_exp(np.array([0.0, 0.0, 0.0])) @ np.stack([x, np.cross(z, x), z], axis=1)
    R = R @ so3_exp(np.array([0.2, -0.3, 0.4]))              # tilted
    tr = 2.0 * z - R @ obj.mean(axis=0)
    pc = obj @ R.T + tr
    rays = _unit(pc)
    ang = np.degrees(np.arccos(rays[:, 2]))
    assert ang.min() > 90
    Re, te = planar_pose_from_rays(rays, obj)
    assert rot_err_deg(Re, R) < 1e-6 and np.linalg.norm(te - tr) < 1e-7
    # with noise the DLT is close, the refinement reaches the noise level
    rng = np.random.default_rng(1)
    noisy = _unit(rays + 2e-4 * rng.normal(size=rays.shape))
    Re, te = planar_pose_from_rays(noisy, obj)
    dlt_err = rot_err_deg(Re, R)
    zero = np.zeros(len(obj), int)
    _, _, rms_dlt = refine_poses(noisy, obj, zero, Re[None], te[None], iterations=0)
    Rr, tr2, rms = refine_poses(noisy, obj, zero, Re[None], te[None])
    assert 1e-4 < dlt_err < 0.5 and rot_err_deg(Rr[0], R) < 0.1
    # unit-ray noise of 2e-4 per axis leaves ~2e-4 x sqrt(2 - 6/54) in the tangent plane
    assert 1.5e-4 < rms[0] < 3e-4 and rms[0] <= rms_dlt[0]
    assert planar_pose_from_rays(rays[:3], obj[:3]) is None


def test_robust_average_pose_ignores_outliers():
    rng = np.random.default_rng(2)
    R0 = so3_exp(np.array([0.3, -0.2, 1.0]))
    t0 = np.array([0.1, -0.2, 0.05])
    Rs = np.stack([so3_exp(rng.normal(scale=1e-3, size=3)) @ R0 for _ in range(20)])
    ts = t0 + rng.normal(scale=1e-3, size=(20, 3))
    Rs[3] = so3_exp(np.array([0, 0, np.pi])) @ R0          # a flipped board labelling
    ts[3] += 0.5
    Rm, tm, inl = robust_average_pose(Rs, ts)
    assert not inl[3] and inl.sum() >= 17
    assert rot_err_deg(Rm, R0) < 0.05 and np.linalg.norm(tm - t0) < 1e-3


def test_disconnected_camera_is_named():
    R = {(0, 0): np.eye(3), (1, 0): np.eye(3), (2, 5): np.eye(3)}
    t = {k: np.zeros(3) for k in R}
    with pytest.raises(EstimationError, match=r"camera cam2 never sees the board at the same "
                                              r"time as cam0"):
        initial_rig(R, t, 3, 0, ["cam0", "cam1", "cam2"])


# ---------------------------------------------------------------------------- BA Jacobians
def _small_problem(model: str, weighting: str):
    tg = target_from_dict(CHARUCO)
    cams, R, t = stereo_rig(model)
    syn = simulate_observations(tg, cams, R, t, num_frames=6, pixel_sigma=0.5, seed=3)
    d = syn.detections
    obj = tg.object_points()[d.corner_id]
    obs = Observations(d.camera, d.frame, obj, d.pixel)
    # perturb the truth so that residuals are not zero
    rng = np.random.default_rng(4)
    cams2 = [c.with_params(c.params * (1 + 1e-3 * rng.normal(size=c.num_params))) for c in cams]
    st = RigState(cams2, R.copy(), t.copy(), syn.rig_from_board_R, syn.rig_from_board_t)
    ba = CalibratingBA(obs, st, reference=0, pixel_sigma=0.5, weighting=weighting)
    pred = st.predicted(obs)
    return ba, st, np.degrees(np.arccos(pred[:, 2] / np.linalg.norm(pred, axis=1)))


@pytest.mark.parametrize("model, weighting", [("OPENCV_FISHEYE", "covariance"),
                                              ("EUCM", "covariance"),
                                              ("OPENCV_FISHEYE", "isotropic")])
def test_bundle_jacobian_matches_finite_differences(model, weighting):
    import scipy.sparse as sp

    ba, st, ang = _small_problem(model, weighting)
    assert np.sum(ang > 90) > 5          # the check covers rays beyond 90 degrees
    r, rows, cols, vals, Jb = ba.linearize(st)
    N = len(r)
    Jg = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(2 * N, ba.G)).toarray()
    np.testing.assert_allclose(r, ba.residuals(st), atol=1e-12)
    rng = np.random.default_rng(5)
    values = np.concatenate([c.params for c in st.cameras])
    for k in rng.choice(ba.G, 12, replace=False):
        dg = np.zeros(ba.G)
        h = 1e-6 * max(1.0, abs(values[k])) if k < len(values) else 1e-6
        dg[k] = h
        rp = ba.residuals(ba._apply(st, dg, np.zeros((ba.T, 6))))
        rm = ba.residuals(ba._apply(st, -dg, np.zeros((ba.T, 6))))
        num = ((rp - rm) / (2 * h)).ravel()
        scale = np.abs(num).max()
        assert np.abs(Jg[:, k] - num).max() < 2e-6 * scale + 1e-7, ba.param_names[k]
    view = ba.obs.view
    for v, j in [(0, 0), (1, 4), (2, 2), (3, 5)]:
        db = np.zeros((ba.T, 6))
        db[v, j] = 1e-6
        rp = ba.residuals(ba._apply(st, np.zeros(ba.G), db))
        rm = ba.residuals(ba._apply(st, np.zeros(ba.G), -db))
        num = (rp - rm) / 2e-6
        an = np.where((view == v)[:, None], Jb[:, :, j], 0.0)
        assert np.abs(an - num).max() < 2e-6 * np.abs(num).max()


# ---------------------------------------------------------------------------- end to end
def _truth_errors(res, syn):
    out = []
    for c, cam in enumerate(syn.cameras):
        p, p0 = res.state.cameras[c].params, cam.params
        out.append({"focal_pct": float(100 * np.abs(p[:2] / p0[:2] - 1).max()),
                    "pp_px": float(np.abs(p[2:4] - p0[2:4]).max()),
                    "rot_deg": rot_err_deg(res.state.cam_R[c], syn.cam_from_rig_R[c]),
                    "t_mm": float(1000 * np.linalg.norm(res.state.cam_t[c]
                                                        - syn.cam_from_rig_t[c]))})
    return out


@pytest.mark.parametrize("target, model, rig", [(CHESS, "OPENCV_FISHEYE", "four"),
                                                (CHARUCO, "EUCM", "stereo")])
def test_noise_free_observations_are_reproduced_exactly(target, model, rig):
    tg = target_from_dict(target)
    cams, R, t = four_camera_rig(model) if rig == "four" else stereo_rig(model)
    syn = simulate_observations(tg, cams, R, t, num_frames=24, pixel_sigma=0.0, seed=11)
    res = calibrate_detections(syn.detections, tg, CalibrationConfig(model=model))
    for e in _truth_errors(res, syn):
        assert e["focal_pct"] < 1e-8 and e["pp_px"] < 1e-7
        assert e["rot_deg"] < 1e-8 and e["t_mm"] < 1e-6
    assert np.sqrt(np.mean(np.sum(res.pixel_residual ** 2, 1))) < 1e-7
    assert np.sum(res.ray_angle_deg > 90) > 10
    assert not res.rejected


def test_noisy_observations_agree_with_their_standard_deviations():
    """Errors against the truth are consistent with the reported sigmas (two-sided): the
    a-posteriori variance factor is ~1 and the normalised errors have unit RMS."""
    tg = target_from_dict(CHESS)
    cams, R, t = four_camera_rig()
    sigma = 0.3
    syn = simulate_observations(tg, cams, R, t, num_frames=40, pixel_sigma=sigma, seed=5)
    res = calibrate_detections(syn.detections, tg, CalibrationConfig(loss="none"))
    sol = res.solution
    assert 0.9 < sol.variance_factor < 1.1 and sol.converged
    rms = np.sqrt(np.mean(np.sum(res.pixel_residual ** 2, 1)))
    assert 0.9 * sigma * math.sqrt(2) < rms < 1.05 * sigma * math.sqrt(2)
    sd = np.sqrt(np.diag(sol.covariance))
    err = []
    for c in range(4):
        err += list(res.state.cameras[c].params - cams[c].params)
    for c in range(1, 4):
        err += list(so3_log(res.state.cam_R[c] @ R[c].T)) + list(res.state.cam_t[c] - t[c])
    z = np.asarray(err) / sd
    assert 0.6 < np.sqrt(np.mean(z ** 2)) < 1.5 and np.abs(z).max() < 4.5
    # sigmas are plausible in absolute terms: focal ~0.1-0.5 px, rotation ~0.01-0.2 deg
    fx = sol.param_names.index("cam1.fx")
    assert 0.05 < sd[fx] < 0.6
    rx = sol.param_names.index("cam1.cam_from_rig.rx")
    assert 0.005 < np.degrees(sd[rx]) < 0.2
    assert np.sum(res.ray_angle_deg > 90) > 10


def test_sandwich_covariance_equals_its_dense_definition():
    """The sandwich covariance of the globals (board poses eliminated by the Schur complement)
    equals H^-1 (sum_i J_i^T psi_i psi_i^T J_i) H^-1 of the full dense problem, psi_i the
    residual scaled by (I - h_i)^-1/2 with h_i the 2x2 block of the hat matrix."""
    import scipy.sparse as sp

    ba, st, _ = _small_problem("OPENCV_FISHEYE", "covariance")
    ba.covariance_model = "sandwich"
    ba.loss = "huber"
    sol = ba.adjust(st, covariance=True, max_iterations=3, threshold=1.5)
    assert sol.covariance_model == "sandwich"
    r, rows, cols, vals, Jb = ba.linearize(sol.state)
    w = sol.robust_weight
    N, G, T = len(r), ba.G, ba.T
    Jg = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(2 * N, G)).toarray()
    Jbd = np.zeros((2 * N, 6 * T))
    for k in range(2):
        Jbd[(2 * np.arange(N) + k)[:, None], (6 * ba.obs.view)[:, None] + np.arange(6)] = Jb[:, k]
    J = np.hstack([Jg, Jbd]).reshape(N, 2, -1)
    H_inv = np.linalg.inv(np.einsum("n,nip,niq->pq", w, J, J))
    h = w[:, None, None] * np.einsum("nip,pq,njq->nij", J, H_inv, J)
    psi = np.stack([scipy_sqrtm_inv(np.eye(2) - h[i]) @ (w[i] * r[i]) for i in range(N)])
    phi = np.einsum("nip,ni->np", J, psi)
    dense = (H_inv @ phi.T @ phi @ H_inv)[:G, :G]
    np.testing.assert_allclose(sol.covariance, dense, rtol=1e-6, atol=1e-12 * np.abs(dense).max())
    np.testing.assert_allclose(sol.covariance_white, sol.variance_factor * H_inv[:G, :G],
                               rtol=1e-6, atol=1e-12 * np.abs(H_inv).max())


def scipy_sqrtm_inv(a: np.ndarray) -> np.ndarray:
    ev, U = np.linalg.eigh(0.5 * (a + a.T))
    return (U / np.sqrt(ev)) @ U.T


def _errors_over_sigma(rim_power: float | None, draws: int) -> tuple[float, float]:
    """Pooled RMS of (error / sigma) of every global parameter over noise draws, with the white
    and the sandwich covariance: stereo rig, 12 board poses, the adjustment started at the
    truth; corner noise 0.3 px, or 0.05 + 0.6 (angle / 90 deg)^p px (rim_power = p)."""
    tg = target_from_dict(CHESS)
    cams, R, t = stereo_rig()
    syn = simulate_observations(tg, cams, R, t, num_frames=12, pixel_sigma=0.0, seed=0)
    d = syn.detections
    ang = np.zeros(len(d.pixel))
    for c, cam in enumerate(cams):
        m = d.camera == c
        ang[m] = np.degrees(np.arccos(np.clip(cam.unproject(d.pixel[m])[:, 2], -1, 1)))
    sigma = 0.3 if rim_power is None else 0.05 + 0.6 * (ang / 90.0) ** rim_power
    truth = RigState(list(cams), R, t, syn.rig_from_board_R, syn.rig_from_board_t)
    zw, zs = [], []
    for k in range(draws):
        rng = np.random.default_rng(100 + k)
        pix = d.pixel + rng.normal(size=d.pixel.shape) * np.reshape(sigma, (-1, 1))
        obs = Observations(d.camera, d.frame, tg.object_points()[d.corner_id], pix)
        ba = CalibratingBA(obs, truth, pixel_sigma=0.3, loss="none",
                           covariance_model="sandwich")
        sol = ba.adjust(truth.copy(), covariance=True)
        st = sol.state
        err = np.r_[st.cameras[0].params - cams[0].params, st.cameras[1].params - cams[1].params,
                    so3_log(st.cam_R[1] @ R[1].T), st.cam_t[1] - t[1]]
        zw.append(err / np.sqrt(np.diag(sol.covariance_white)))
        zs.append(err / np.sqrt(np.diag(sol.covariance)))
    return float(np.sqrt(np.mean(np.square(zw)))), float(np.sqrt(np.mean(np.square(zs))))


@pytest.mark.slow
def test_sandwich_sigma_is_honest_where_the_noise_grows_towards_the_rim():
    """Corner noise that grows towards the image circle, where corners weigh most for the
    relative pose and the distortion: the white covariance (one noise level, the variance
    factor) is optimistic, the sandwich is not; with white noise both agree (8 draws each,
    22 parameters; measured white / sandwich 1.73 / 1.08 at the rim, 0.92 / 0.92 with
    white noise; docs/calibration.md)."""
    white, sandwich = _errors_over_sigma(6.0, 8)
    assert 0.8 < sandwich < 1.15 and white > 1.08 * sandwich, (white, sandwich)
    white, sandwich = _errors_over_sigma(None, 4)
    assert 0.7 < sandwich < 1.3 and abs(white / sandwich - 1) < 0.08, (white, sandwich)


def test_focal_is_unbiased_over_seeds():
    """A ray residual weighted by a fixed angular sigma overestimates f by ~0.3% here; the
    covariance weighting must not (mean error over seeds well inside its standard error)."""
    tg = target_from_dict(CHESS)
    errs, sds = [], []
    for seed in range(4):
        cams, R, t = stereo_rig()
        syn = simulate_observations(tg, cams, R, t, num_frames=20, pixel_sigma=0.3, seed=seed)
        res = calibrate_detections(syn.detections, tg, CalibrationConfig(loss="none"))
        errs.append(res.state.cameras[0].params[0] - cams[0].params[0])
        sds.append(np.sqrt(res.solution.covariance[0, 0]))
    assert abs(np.mean(errs)) < 2.0 * np.mean(sds) / math.sqrt(len(errs)) + 1e-9


def test_outlier_view_is_rejected_and_reported():
    tg = target_from_dict(CHESS)
    cams, R, t = stereo_rig()
    syn = simulate_observations(tg, cams, R, t, num_frames=30, pixel_sigma=0.2, seed=8)
    d = syn.detections
    # camera 1's view of frame f: corners shifted by a wrong sub-pixel refinement (3 px)
    f = int(np.flatnonzero(d.found[1])[4])
    rows = np.flatnonzero((d.camera == 1) & (d.frame == f))
    rng = np.random.default_rng(0)
    d.pixel[rows] += rng.normal(scale=3.0, size=(len(rows), 2))
    res = calibrate_detections(d, tg, CalibrationConfig())
    rej = [r for r in res.rejected if r["camera"] == "cam1"]
    assert [r["frame"] for r in rej] == [d.frame_names[f]]
    assert rej[0]["rms_px"] > 2.0 and "median" in rej[0]["reason"]
    assert not np.any((res.obs.camera == 1) & (res.obs_frame == f))
    e = _truth_errors(res, syn)
    assert e[1]["focal_pct"] < 0.3 and e[1]["rot_deg"] < 0.1


def test_one_far_off_corner_costs_the_corner_not_its_view():
    """A view with one corner 15 px off (a detector's misplaced corner) keeps its other
    corners: the corner is removed (single-camera adjustment), the view is used, and the rig
    is the one calibrated without that corner."""
    tg = target_from_dict(CHESS)
    cams, R, t = stereo_rig()
    syn = simulate_observations(tg, cams, R, t, num_frames=20, pixel_sigma=0.2, seed=9)
    d = syn.detections
    rows = []
    for c, k in ((0, 2), (1, 3), (1, 7)):
        f = int(np.flatnonzero(d.found[c])[k])
        rows.append(int(np.flatnonzero((d.camera == c) & (d.frame == f))[17]))
    clean = d.select(~np.isin(np.arange(len(d.camera)), rows))
    d.pixel[rows] += [[15.0, -4.0], [-9.0, 12.0], [11.0, 11.0]]
    res = calibrate_detections(d, tg, CalibrationConfig())
    assert not res.rejected
    assert res.corners_rejected == {"cam0": 1, "cam1": 2}
    assert len(res.obs) == len(clean.camera)
    ref = calibrate_detections(clean, tg, CalibrationConfig())
    for a, b in zip(res.state.cameras, ref.state.cameras):
        np.testing.assert_allclose(a.params, b.params, rtol=1e-6)
    assert rot_err_deg(res.state.cam_R[1], ref.state.cam_R[1]) < 1e-5


def test_camera_without_shared_frames_is_a_clear_error():
    tg = target_from_dict(CHESS)
    cams, R, t = four_camera_rig()
    syn = simulate_observations(tg, cams, R, t, num_frames=40, pixel_sigma=0.2, seed=9)
    d = syn.detections
    # drop every view of cam3 taken while another camera saw the board
    shared = d.found.sum(0) > 1
    drop = (d.camera == 3) & shared[d.frame]
    d = d.select(~drop)
    with pytest.raises(EstimationError, match="camera cam3 never sees the board at the same "
                                              "time as cam0"):
        calibrate_detections(d, tg, CalibrationConfig())


def test_fixed_parameters_stay_fixed():
    tg = target_from_dict(CHESS)
    cams, R, t = stereo_rig()
    syn = simulate_observations(tg, cams, R, t, num_frames=20, pixel_sigma=0.2, seed=10)
    cfg = CalibrationConfig(fix_params=["k4", "cam1.k3"])
    res = calibrate_detections(syn.detections, tg, cfg)
    assert res.state.cameras[0].params[7] == 0.0 and res.state.cameras[1].params[6] == 0.0
    assert res.state.cameras[0].params[6] != 0.0
    assert "cam0.k4" not in res.solution.param_names
    with pytest.raises(ConfigError, match="'cam1.k9' is no parameter of OPENCV_FISHEYE"):
        calibrate_detections(syn.detections, tg, CalibrationConfig(fix_params=["cam1.k9"]))


# ---------------------------------------------------------------------------- labelling
def _draw_board(nx, ny, H):
    """A chessboard image (nx x ny inner corners) warped by homography H, and its corners."""
    import cv2

    s = 40
    W0, H0 = (nx + 3) * s, (ny + 3) * s
    tex = np.full((H0, W0), 230, np.uint8)
    # square (a, b) spans corners a-1..a, b-1..b; corner (i, j) sits at ((i+1) s, (j+1) s);
    # square (0, 0), diagonally outside corner 0, is dark
    for b in range(ny + 1):
        for a in range(nx + 1):
            if (a + b) % 2 == 0:
                tex[b * s:(b + 1) * s, a * s:(a + 1) * s] = 20
    img = cv2.warpPerspective(tex, H, (640, 480), borderValue=230)
    j, i = np.mgrid[0:ny, 0:nx]
    pts = np.stack([(i.ravel() + 1) * s, (j.ravel() + 1) * s, np.ones(nx * ny)], 1) @ H.T
    return img, pts[:, :2] / pts[:, 2:]


@pytest.mark.parametrize("turn", [0, 180])
def test_canonical_chessboard_labels_are_unique(turn):
    """Whatever order OpenCV returns (reversed, mirrored), the canonical labelling puts corner
    0 at the dark outer square and keeps the grid positively oriented."""
    nx, ny = 9, 6
    a = math.radians(20 + turn)
    H = np.array([[math.cos(a), -math.sin(a), 320], [math.sin(a), math.cos(a), 240],
                  [0, 0, 1.0]]) @ np.array([[1, 0, -200], [0, 1, -140], [0, 0, 1.0]])
    img, truth = _draw_board(nx, ny, H)
    g = truth.reshape(ny, nx, 2)
    for given in (g, g[::-1], g[:, ::-1], g[::-1, ::-1]):
        out = canonical_chessboard(img, given.reshape(-1, 2).copy(), nx, ny)
        np.testing.assert_allclose(out, truth, atol=1e-9)


# ---------------------------------------------------------------------------- fisheye rim
def _render_fisheye_board(cam, R, t, nx=9, ny=6, sq=0.04, ss=3):
    """Ray-cast a chessboard (cam_from_board R, t; corner (i, j) at (i sq, j sq, 0), square
    (0, 0) diagonally outside corner 0 dark) through a fisheye model, ss x ss supersampled."""
    H, W = cam.height, cam.width
    off = (np.arange(ss) + 0.5) / ss - 0.5
    acc = np.full((H, W), 90.0 * ss * ss)
    n = R[:, 2]
    # ray-cast only around the board (its outline with the margin square, projected)
    edge = np.array([[-1, -1], [nx, -1], [nx, ny], [-1, ny]], float) * sq
    s_ = np.linspace(0, 1, 50)[:, None]
    outline = np.concatenate([edge[k] + s_ * (edge[(k + 1) % 4] - edge[k]) for k in range(4)])
    opx, _ = cam.project(np.c_[outline, np.zeros(len(outline))] @ R.T + t)
    x0, y0 = np.maximum(np.floor(opx.min(0)) - 4, 0).astype(int)
    x1, y1 = np.minimum(np.ceil(opx.max(0)) + 5, [W, H]).astype(int)
    for dy in off:
        for dx in off:
            v, u = np.mgrid[y0:y1, x0:x1].astype(float)
            rays = cam.unproject(np.stack([u + dx, v + dy], -1).reshape(-1, 2))
            den = rays @ n
            s = np.where(np.abs(den) > 1e-9, (n @ t) / np.where(den == 0, 1, den), -1)
            q = (s[:, None] * rays - t) @ R                      # board coordinates
            a = np.floor(q[:, 0] / sq + 1).astype(int)
            b = np.floor(q[:, 1] / sq + 1).astype(int)
            on = (s > 0) & (a >= -1) & (a <= nx + 1) & (b >= -1) & (b <= ny + 1)
            sq_on = on & (a >= 0) & (a <= nx) & (b >= 0) & (b <= ny)
            val = np.full(len(s), 90.0)
            val[on] = 235.0
            val[sq_on & ((a + b) % 2 == 0)] = 20.0
            acc[y0:y1, x0:x1] += val.reshape(y1 - y0, x1 - x0) - 90.0
    img = acc / ss ** 2
    _, valid = cam.unproject_with_validity(np.stack(np.meshgrid(np.arange(W), np.arange(H)),
                                                    -1).reshape(-1, 2).astype(float))
    img[~valid.reshape(H, W)] = 0
    return np.clip(img, 0, 255).astype(np.uint8)


def test_board_near_the_image_circle_is_found_in_virtual_views():
    """A board 60-93 degrees off a 185-degree fisheye's axis, curved in the image, next to the
    image circle: found in a virtual perspective view, mapped back with labels that match the
    board frame (errors are by corner id) and sub-pixel accurate (measured: median 0.10 px,
    max 0.23 px), corners beyond 90 degrees included."""
    from mvba.calibration.detect import detect_chessboard_virtual, virtual_views

    cam = fisheye_185()
    tg = target_from_dict({"type": "chessboard", "inner_corners": [9, 6], "square_size": 0.04})
    obj = tg.object_points()
    a = math.radians(80)
    z = np.array([math.sin(a), 0.1, math.cos(a)])
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1) @ so3_exp(np.array([0.15, 0.2, 0.1]))
    t = 0.75 * z - R @ obj.mean(axis=0)
    img = _render_fisheye_board(cam, R, t)
    truth, valid = cam.project(obj @ R.T + t)
    ang = np.degrees(np.arccos(_unit(obj @ R.T + t)[:, 2]))
    assert valid.all() and ang.max() > 90 and ang.min() > 60 and np.sum(ang > 90) >= 2
    ids, px, how = detect_chessboard_virtual(img, tg, cam, virtual_views(cam), 5)
    assert len(ids) == 54 and how.startswith("virtual view")
    err = np.linalg.norm(px - truth, axis=1)
    # labels agree with the board frame (printed side seen, dark square outside corner 0)
    assert np.median(err) < 0.15 and err.max() < 0.5


# ---------------------------------------------------------------------------- calibration room
def _room_problem():
    """The small stereo problem with its corners split over two boards: board 1 holds the odd
    corner ids, expressed in its own frame (board0_from_board1 = S)."""
    ba0, st0, _ = _small_problem("OPENCV_FISHEYE", "covariance")
    obs = ba0.obs
    board = (np.arange(len(obs)) % 2).astype(int)
    S_R, S_t = so3_exp(np.array([0.3, -0.2, 0.5])), np.array([0.4, -0.1, 0.2])
    obj = obs.obj.copy()
    obj[board == 1] = (obj[board == 1] - S_t) @ S_R          # board-1 frame
    obs2 = Observations(obs.camera, obs.view, obj, obs.pixel, board)
    st = RigState(st0.cameras, st0.cam_R, st0.cam_t, st0.board_R, st0.board_t,
                  np.stack([np.eye(3), S_R]), np.stack([np.zeros(3), S_t]))
    np.testing.assert_allclose(st.predicted(obs2), st0.predicted(obs), atol=1e-12)
    return CalibratingBA(obs2, st, reference=0, pixel_sigma=0.5), st


def test_room_bundle_jacobian_of_board_poses_matches_finite_differences():
    import scipy.sparse as sp

    ba, st = _room_problem()
    cols = [k for k, n in enumerate(ba.param_names) if n.startswith("board1.board0_from_board")]
    assert len(cols) == 6 and not any(n.startswith("board0.") for n in ba.param_names)
    r, rows, cc, vals, Jb = ba.linearize(st)
    N = len(r)
    Jg = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cc))),
                       shape=(2 * N, ba.G)).toarray()
    on_board1 = np.repeat(ba.obs.board == 1, 2)
    for k in cols:
        dg = np.zeros(ba.G)
        dg[k] = 1e-6
        rp = ba.residuals(ba._apply(st, dg, np.zeros((ba.T, 6))))
        rm = ba.residuals(ba._apply(st, -dg, np.zeros((ba.T, 6))))
        num = ((rp - rm) / 2e-6).ravel()
        assert np.abs(num).max() > 1.0
        assert np.all(num[~on_board1] == 0) and np.all(Jg[~on_board1, k] == 0)
        assert np.abs(Jg[:, k] - num).max() < 2e-6 * np.abs(num).max(), ba.param_names[k]


def _room_detections(frames: int, noise: float, seed: int = 0):
    """Exact corners of the configs/simulate/calib_uav4_room.yaml room (4 boards) with noise,
    and the true board layout (board0_from_board, from the boards' poses in frame 0)."""
    from mvba.config import override
    from mvba.synthetic.calibration import exact_corner_detections, room_poses
    from mvba.synthetic.stage import build_scene, load_simulate_config

    cfg = override(load_simulate_config("calib_uav4_room"), {"frames": frames})
    det, boards, rig = exact_corner_detections(cfg, noise, seed)
    _, traj, world, _ = build_scene(cfg)
    R_wb, t_wb = room_poses(world, rig, traj.R[0], traj.t[0], frames, cfg.calibration, cfg.seed)
    Rr, tr = R_wb[0, 0].T @ R_wb[0], np.einsum("ji,bj->bi", R_wb[0, 0], t_wb[0] - t_wb[0, 0])
    return det, boards, rig, (Rr, tr)


def test_room_noise_free_is_reproduced_exactly():
    """Four boards around the uav4 rig: intrinsics, cam_from_rig of the backward pair and the
    board layout come back exactly, although no board is shared by a forward and a backward
    camera at one instant in most frames."""
    det, boards, rig, (Rr, tr) = _room_detections(16, 0.0)
    res = calibrate_detections(det, boards, CalibrationConfig())
    R0, t0 = rig.cameras[0].cam_from_rig.rotation_matrix, rig.cameras[0].cam_from_rig.translation
    for c, rc in enumerate(rig.cameras):
        p, p0 = res.state.cameras[c].params, rc.camera.params
        assert np.abs(p / p0 - 1).max() < 1e-8
        Ra = rc.cam_from_rig.rotation_matrix @ R0.T
        assert rot_err_deg(res.state.cam_R[c], Ra) < 1e-8
        assert np.linalg.norm(res.state.cam_t[c] - (rc.cam_from_rig.translation - Ra @ t0)) \
            < 1e-9
    for b in range(1, 4):
        assert rot_err_deg(res.state.sub_R[b], Rr[b]) < 1e-8
        assert np.linalg.norm(res.state.sub_t[b] - tr[b]) < 1e-9
    assert res.initial["board_edges"] and not res.rejected


def test_room_errors_agree_with_their_standard_deviations():
    """Noisy room (0.085 px, the rendered sets' corner RMS): the a-posteriori variance factor
    matches the noise (two-sided), and the backward pair's cam_from_rig errors lie within
    4 sigma of the reported sigma, which is itself below the 0.01 deg / 0.5 mm target."""
    det, boards, rig, _ = _room_detections(40, 0.085, seed=3)
    res = calibrate_detections(det, boards, CalibrationConfig())
    sol = res.solution
    assert 0.8 < sol.variance_factor / (0.085 / 0.3) ** 2 < 1.2
    sd = np.sqrt(np.diag(sol.covariance))
    R0, t0 = rig.cameras[0].cam_from_rig.rotation_matrix, rig.cameras[0].cam_from_rig.translation
    for c in (2, 3):
        k = sol.param_names.index(f"cam{c}.cam_from_rig.rx")
        Ra = rig.cameras[c].cam_from_rig.rotation_matrix @ R0.T
        e_rot = so3_log(res.state.cam_R[c] @ Ra.T)
        e_t = res.state.cam_t[c] - (rig.cameras[c].cam_from_rig.translation - Ra @ t0)
        assert np.all(np.abs(e_rot) < 4 * sd[k:k + 3]) and np.all(np.abs(e_t) < 4 * sd[k + 3:k + 6])
        assert math.degrees(np.linalg.norm(sd[k:k + 3])) < 0.01
        assert 1000 * np.linalg.norm(sd[k + 3:k + 6]) < 0.5


def test_board_set_rejects_patterns_that_fit_into_each_other():
    from mvba.calibration.multiboard import BoardSet

    a = target_from_dict(CHESS, "a.yaml")
    b = target_from_dict({**CHESS, "inner_corners": [7, 4]}, "b.yaml")
    with pytest.raises(ConfigError, match="fits inside"):
        BoardSet((a, b))
    c = target_from_dict({**CHESS, "inner_corners": [7, 8]}, "c.yaml")
    bs = BoardSet((a, c))
    assert bs.num_corners == 54 + 56 and list(bs.offsets) == [0, 54, 110]
    assert np.array_equal(np.bincount(bs.board_of()), [54, 56])
    with pytest.raises(ConfigError, match="must all be chessboards"):
        BoardSet((a, target_from_dict(CHARUCO, "d.yaml")))


def test_board_set_of_charuco_boards_needs_disjoint_marker_ids():
    from mvba.calibration.multiboard import BoardSet

    a = target_from_dict(CHARUCO, "a.yaml")                          # ids 0..16
    b = target_from_dict({**CHARUCO, "first_marker": 10}, "b.yaml")
    with pytest.raises(ConfigError, match=r"use the same marker ids \(10..16\).*first_marker: 17"):
        BoardSet((a, b))
    # DICT_5X5_50 shares its codes with DICT_5X5_100: the same ids clash there too
    with pytest.raises(ConfigError, match="same marker ids"):
        BoardSet((a, target_from_dict({**CHARUCO, "dictionary": "DICT_5X5_50"}, "e.yaml")))
    c = target_from_dict({**CHARUCO, "first_marker": 17}, "c.yaml")
    d = target_from_dict({**CHARUCO, "dictionary": "DICT_4X4_50"}, "d.yaml")   # other codes
    bs = BoardSet((a, c, d))
    assert bs.type == "charuco" and list(bs.offsets) == [0, 24, 48, 72]


def test_charuco_boards_with_other_ids_are_not_confused():
    """A board drawn with markers 35.. is found by its own target and not by a target with
    markers 0.. (the detector matches marker ids), so boards of a room are told apart."""
    import cv2

    from mvba.calibration.detect import detect_charuco
    from mvba.synthetic.boards import make_board

    spec = {"type": "charuco", "squares": [10, 7], "square_size": 0.08, "marker_size": 0.06,
            "dictionary": "DICT_4X4_250", "px_per_square": 32}
    img = make_board({**spec, "first_marker": 35}).image
    img = cv2.copyMakeBorder(img, 20, 20, 20, 20, cv2.BORDER_CONSTANT, value=128)
    spec.pop("px_per_square")
    own = target_from_dict({**spec, "first_marker": 35})
    ids, _, _ = detect_charuco(img, own, 3)
    assert len(ids) == 54
    for first in (0, 70):
        ids, _, how = detect_charuco(img, target_from_dict({**spec, "first_marker": first}), 3)
        assert len(ids) == 0 and how.startswith("board not found"), first


def test_charuco_board_set_is_detected_in_one_pass():
    """Two boards with markers 0.. and 35.. in one image: `detect_charuco` with the board set
    finds both with global corner ids (board 1's after board 0's 54) and the same pixels as
    the one-board detection of each."""
    import cv2

    from mvba.calibration.detect import detect_charuco
    from mvba.calibration.multiboard import BoardSet
    from mvba.synthetic.boards import make_board

    spec = {"type": "charuco", "squares": [10, 7], "square_size": 0.08, "marker_size": 0.06,
            "dictionary": "DICT_4X4_250"}
    imgs = [make_board({**spec, "first_marker": f, "px_per_square": 32}).image for f in (0, 35)]
    img = cv2.copyMakeBorder(np.hstack(imgs), 20, 20, 20, 20, cv2.BORDER_CONSTANT, value=128)
    targets = [target_from_dict({**spec, "first_marker": f}) for f in (0, 35)]
    ids, px, how = detect_charuco(img, BoardSet(tuple(targets)), 3)
    assert how == "charuco" and np.array_equal(ids, np.arange(108))
    for b, t in enumerate(targets):
        ids_b, px_b, _ = detect_charuco(img, t, 3)
        assert np.array_equal(ids_b, np.arange(54))
        np.testing.assert_allclose(px[54 * b:54 * (b + 1)], px_b, atol=1e-9)


def _small_charuco_image(square_px: int, seed: int):
    """The 10x7 board (configs/targets/charuco_10x7.yaml) drawn with `square_px` pixel
    squares (area-averaged), seen in perspective, blurred (0.5 px) and noisy (1 grey level);
    returns the image and the true corner pixels by id."""
    import cv2

    from mvba.synthetic.boards import make_board

    b = make_board({"type": "charuco", "squares": [10, 7], "square_size": 0.08,
                    "marker_size": 0.06, "dictionary": "DICT_4X4_50", "px_per_square": 64})
    s = square_px / 64.0
    small = cv2.resize(b.image.astype(np.float32), None, fx=s, fy=s,
                       interpolation=cv2.INTER_AREA)
    H = np.array([[1.0, 0.1, 40], [-0.05, 0.9, 30], [0.0004, 0.0002, 1]])
    img = cv2.warpPerspective(small, H, (12 * square_px + 80, 9 * square_px + 60),
                              flags=cv2.INTER_LINEAR, borderValue=128)
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(img, (0, 0), 0.5) + rng.normal(0, 1.0, img.shape)
    uv = (b.corners[:, :2] - [b.x0, b.y0]) / b.texel - 0.5        # texel centres
    truth = cv2.perspectiveTransform(((uv + 0.5) * s - 0.5).reshape(-1, 1, 2), H)
    return np.clip(img, 0, 255).astype(np.uint8), truth.reshape(-1, 2)


@pytest.mark.parametrize("square_px", [13, 14])
def test_charuco_markers_of_few_pixels_decode_in_the_enlarged_image(square_px):
    """Squares of 13-14 px (markers of 10 px, 1.6 px per bit, as a 0.8 m board 1 m from a
    152 px/rad fisheye): the ArUco detector on the image itself finds few corners (measured
    5 / 5 of 54), on the 2x enlarged image 4-8x more (20 / 41), and these are at the true
    pixels (median 0.060 / 0.049 px, max 0.20 / 0.15 px; cornerSubPix alone, before the edge
    refinement: 0.19 / 0.15, max 0.28 / 0.27) after refinement in the original image."""
    from mvba.calibration.detect import detect_charuco

    tg = load_target_10x7()
    img, truth = _small_charuco_image(square_px, square_px)
    n1 = len(detect_charuco(img, tg, 5, upscale=1)[0])
    ids, px, _ = detect_charuco(img, tg, 5, upscale=2)
    assert len(ids) >= 18 and len(ids) >= 3 * n1
    err = np.linalg.norm(px - truth[ids], axis=1)
    assert 0.02 < np.median(err) < 0.1 and err.max() < 0.3


@pytest.mark.parametrize("square_px", [14, 20, 30])
def test_charuco_edge_refinement_beats_cornersubpix(square_px):
    """The same perspective board, corners started at the truth + 0.2 px noise: cornerSubPix
    with the narrow ChArUco window, then `refine_charuco_edges` from its result. Measured
    (median / max px): 14 px squares 0.158 / 0.273 -> 0.051 / 0.111, 20 px 0.154 / 0.232 ->
    0.046 / 0.096, 30 px 0.163 / 0.377 -> 0.044 / 0.081. A corner without a grid neighbour along
    both axes keeps its input position."""
    from mvba.calibration.detect import (CHARUCO_SPACING_FACTOR, refine_charuco_edges,
                                         refine_corners)

    tg = load_target_10x7()
    img, truth = _small_charuco_image(square_px, square_px)
    rng = np.random.default_rng(1)
    start = truth + rng.normal(0.0, 0.2, truth.shape)
    sub = refine_corners(img, start, 5, CHARUCO_SPACING_FACTOR)
    edge = refine_charuco_edges(img, sub, tg.grid_index())
    e_sub = np.linalg.norm(sub - truth, axis=1)
    e_edge = np.linalg.norm(edge - truth, axis=1)
    assert np.median(e_edge) < 0.5 * np.median(e_sub)
    assert e_edge.max() < 0.2 and e_edge.max() < 0.7 * e_sub.max()
    # corners 0 and 1: neighbours along i only; corner 11 (i = 2, j = 1): none; all unchanged
    keep = np.array([0, 1, 11])
    out = refine_charuco_edges(img, sub[keep], tg.grid_index()[keep])
    np.testing.assert_array_equal(out, sub[keep])


@pytest.mark.parametrize("angle_deg", [30, 70, 85])
def test_charuco_edge_model_at_the_border_of_the_grid(angle_deg):
    """The edge model of `refine_charuco_edges` against the exact image of a board line (80 mm
    squares, 0.8 m away, through the stereo2 fisheye camera): a corner with neighbours on both
    sides gets the parabola through them; a corner with a neighbour on one side only (the
    border of the visible grid, ~half the corners of a 10x7 board) gets the parabola through
    its neighbour and the second neighbour beyond it. The straight chord used before missed the
    curve by 0.09 / 0.25 / 0.34 px within the band (0.3 x spacing) at 30 / 70 / 85 deg and
    pulled those corners inwards (docs/calibration.md). Measured max error with the second
    neighbour: <= 0.0003 px two-sided, <= 0.0007 px one-sided."""
    from mvba.calibration.detect import edge_frame
    from mvba.cameras import camera_from_colmap

    cam = camera_from_colmap("OPENCV_FISHEYE", 752, 480,
                             [152.0, 152.0, 376.3, 238.9, -0.015, 0.002, -0.0006, 5e-5])
    a = math.radians(angle_deg)
    p0 = np.array([math.sin(a), 0.0, math.cos(a)]) * 0.8
    d = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    pix, _ = cam.project(p0 + np.arange(-1, 3)[:, None] * 0.08 * d)     # tau = -1, 0, 1, 2
    dense, _ = cam.project(p0 + np.linspace(-0.08, 0.08, 2001)[:, None] * d)
    q = pix[1:2]
    pn = np.vstack([pix, np.full((1, 2), np.nan)])
    none = np.array([len(pix)])

    def model_error(*nbs):
        u, n, s, b, c = edge_frame(q, pn, *nbs)
        t, h = (dense - q[0]) @ u[0], (dense - q[0]) @ n[0]
        band = np.abs(t) <= 0.3 * s[0]
        return np.abs(b[0] * t[band] + c[0] * t[band] ** 2 - h[band]).max()

    assert model_error(np.array([2]), np.array([0])) < 0.002                # two-sided
    straight = model_error(np.array([2]), none)                             # one-sided, chord
    assert straight > 0.05
    assert model_error(np.array([2]), none, np.array([3]), none) < 0.003   # + second neighbour
    # the mirror case: the neighbours on the -u side only
    u0 = pix[2] - pix[0]
    mirror = np.vstack([pix[::-1], np.full((1, 2), np.nan)])              # tau = 2, 1, 0, -1
    u, n, s, b, c = edge_frame(q, mirror, none, np.array([1]), none, np.array([0]))
    assert np.dot(u[0], u0) < 0                                            # u from the chord
    t, h = (dense - q[0]) @ u[0], (dense - q[0]) @ n[0]
    band = np.abs(t) <= 0.3 * s[0]
    assert np.abs(b[0] * t[band] + c[0] * t[band] ** 2 - h[band]).max() < 0.003


def load_target_10x7():
    return target_from_dict({"type": "charuco", "squares": [10, 7], "square_size": 0.08,
                             "marker_size": 0.06, "dictionary": "DICT_4X4_50"})


def test_room_board_never_seen_with_another_is_a_clear_error():
    """A board that no camera sees in one image together with a linked board has no pose."""
    det, boards, rig, _ = _room_detections(16, 0.0)
    from mvba.calibration.detect import Detections

    # keep board 3 only in images that show no other board
    off = boards.offsets
    b = np.searchsorted(off, det.corner_id, side="right") - 1
    key = det.camera * 1000 + det.frame
    with_other = np.isin(key, key[b != 3])
    keep = (b != 3) | ~with_other
    if not np.any(keep & (b == 3)):
        pytest.skip("board 3 is never seen alone in this set")
    d2 = Detections(det.camera_names, det.frame_names, det.image_sizes, det.camera[keep],
                    det.frame[keep], det.corner_id[keep], det.pixel[keep], det.images, det.found)
    with pytest.raises(EstimationError, match=r"^board 3 \(chessboard 5x10 inner corners, 70 mm "
                                              r"squares\) never appears in one image together "
                                              r"with a board linked to board 0"):
        calibrate_detections(d2, boards, CalibrationConfig())
