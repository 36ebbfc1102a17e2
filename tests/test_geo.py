"""Georeferencing (issue 18): the ENU frame against PROJ, GNSS files, interpolation, the
simulated fixes and the geographic exports."""
from __future__ import annotations

import json

import numpy as np
import pyproj
import pytest

from mvba.errors import ConfigError, InputError
from mvba.geo import LocalTangentFrame, format_gnss, read_gnss
from mvba.geo.export import crs_table_text, geojson_text, kml_text
from mvba.synthetic.gnss import GnssSpec, gnss_csv, simulate_gnss


def _random_points(rng, n, frame: LocalTangentFrame, radius_m: float) -> np.ndarray:
    """(n, 3) WGS84 lat, lon, height of points within `radius_m` of the frame's origin."""
    enu = rng.uniform(-radius_m, radius_m, size=(n, 3)) * [1, 1, 0.05]
    return frame.crs_from_enu(enu)


def test_enu_agrees_with_proj_topocentric_over_random_origins_and_points():
    """mvba's ENU (ECEF through pyproj, rotation in numpy) against PROJ's own topocentric
    conversion, 2,000 points within 20 km of 20 random origins: equal to 1e-6 m."""
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(20):
        f = LocalTangentFrame(rng.uniform(-80, 80), rng.uniform(-180, 180), rng.uniform(-50, 3000))
        llh = np.c_[f.lat_deg + rng.uniform(-0.18, 0.18, 100),
                    f.lon_deg + rng.uniform(-0.18, 0.18, 100), rng.uniform(-100, 5000, 100)]
        topo = pyproj.Transformer.from_pipeline(
            f"+proj=pipeline +step +proj=cart +ellps=WGS84 +step +proj=topocentric "
            f"+ellps=WGS84 +lat_0={f.lat_deg!r} +lon_0={f.lon_deg!r} +h_0={f.height_m!r}")
        ref = np.stack(topo.transform(llh[:, 1], llh[:, 0], llh[:, 2]), axis=-1)
        worst = max(worst, np.abs(f.enu_from_crs(llh) - ref).max())
    assert worst < 1e-6, worst


def test_enu_round_trips_geodetic_and_projected_crs():
    """ENU -> CRS -> ENU over 5,000 random points within 10 km: WGS84 to 1e-7 m, UTM 32N
    (EPSG:25832) to 1e-6 m; the origin maps to 0 and 1 m north of it to (0, 1, 0)."""
    rng = np.random.default_rng(2)
    f = LocalTangentFrame(48.137, 11.575, 520.0)
    enu = rng.uniform(-1e4, 1e4, size=(5000, 3)) * [1, 1, 0.1]
    for crs, tol in (("EPSG:4979", 1e-7), ("EPSG:25832", 1e-6)):
        back = f.enu_from_crs(f.crs_from_enu(enu, crs), crs)
        assert np.abs(back - enu).max() < tol, crs
    assert np.abs(f.enu_from_crs([[48.137, 11.575, 520.0]])).max() < 1e-9
    north = f.crs_from_enu([[0.0, 1.0, 0.0]])
    assert np.abs(f.enu_from_crs(north) - [0, 1, 0]).max() < 1e-8    # ECEF ~6e6 m in float64
    assert north[0, 0] > 48.137 and abs(north[0, 1] - 11.575) < 1e-12


def test_gnss_file_round_trip_and_interpolation(tmp_path):
    """format_gnss -> read_gnss gives the ENU positions back (to the file's 1e-10 deg, ~1e-5
    m); `at` interpolates a straight flight exactly, leaves dropouts and times outside the
    fixes without a position, applies the time offset."""
    f = LocalTangentFrame(-33.9, 151.2, 40.0)
    ts = 100.0 + np.arange(50) * 0.1
    enu = np.c_[2.0 * (ts - 100), -1.0 * (ts - 100), 30 + 0 * ts]
    ts = np.delete(ts, np.arange(20, 30))               # a 1.1 s dropout
    enu = np.delete(enu, np.arange(20, 30), axis=0)
    sig = np.tile([0.02, 0.02, 0.04], (len(ts), 1))
    path = tmp_path / "gnss.csv"
    path.write_text(format_gnss(ts, f.crs_from_enu(enu), sig))
    g = read_gnss(path, origin=f)
    assert np.abs(g.enu - enu).max() < 2e-5 and np.allclose(g.sigma_enu, sig)
    query = np.array([100.05, 101.0, 102.5, 102.95, 99.0, 200.0, 104.9])
    p, s, valid = g.at(query, max_gap_s=0.25)
    assert valid.tolist() == [True, True, False, False, False, False, True]
    want = np.c_[2.0 * (query - 100), -1.0 * (query - 100), 30 + 0 * query]
    assert np.abs(p[valid] - want[valid]).max() < 2e-5
    p2, _, v2 = g.at(query + 0.5, max_gap_s=0.25, time_offset_s=0.5)
    assert v2.tolist() == valid.tolist() and np.abs(p2[valid] - p[valid]).max() < 1e-9
    assert np.isnan(p[~valid]).all() and np.isnan(s[~valid]).all()
    g0 = read_gnss(path)                                # default origin: the first fix
    assert np.abs(g0.enu[0]).max() < 1e-6


@pytest.mark.parametrize("text, expect", [
    ("timestamp,lat,lon\n1,48,11\n2,48,11\n", "lacks the position columns"),
    ("time,lat,lon,height\n1,48,11,5\n2,48,11,5\n", "lacks 'timestamp'"),
    ("timestamp,lat,lon,height\n1,148,11,5\n2,48,11,5\n", "lat and lon swapped"),
    ("timestamp,lat,lon,height\n2,48,11,5\n1,48,11,5\n", "strictly increasing"),
    ("timestamp,lat,lon,height\n1,48,11,nan\n2,48,11,5\n", "not finite"),
    ("timestamp,lat,lon,height,sigma_h,sigma_v\n1,48,11,5,0,1\n2,48,11,5,1,1\n", "expected > 0"),
    ("timestamp,x,y,z\n1,690000,5330000,5\n2,690000,5330000,5\n", "without a '# crs"),
    ("timestamp,lat,lon,height\n1,48,11,5\n", "at least two fixes"),
    ("timestamp,lat,lon,height\n1,48,11\n2,48,11,5\n", "3 fields, the header has 4"),
    ("timestamp,lat,lon,height\n1,48,eleven,5\n2,48,11,5\n", "expected numbers"),
])
def test_bad_gnss_files_give_one_line(tmp_path, text, expect):
    path = tmp_path / "gnss.csv"
    path.write_text(text)
    with pytest.raises(InputError) as e:
        read_gnss(path)
    assert expect in str(e.value) and "\n" not in str(e.value)


def test_projected_gnss_file_and_unknown_crs(tmp_path):
    """x,y,z in UTM 32N with a '# crs:' line: the same ENU as the WGS84 file of the same
    points; an unknown CRS is a one-line ConfigError."""
    f = LocalTangentFrame(48.137, 11.575, 520.0)
    enu = np.array([[0.0, 0, 0], [10, 5, 1], [20, 10, 2]])
    utm = f.crs_from_enu(enu, "EPSG:25832")
    rows = "\n".join(f"{k},{x:.4f},{y:.4f},{z:.4f}" for k, (x, y, z) in enumerate(utm))
    path = tmp_path / "gnss.csv"
    path.write_text(f"# crs: EPSG:25832\ntimestamp,x,y,z\n{rows}\n")
    assert np.abs(read_gnss(path, origin=f).enu - enu).max() < 1e-3
    path.write_text(f"# crs: EPSG:999999\ntimestamp,x,y,z\n{rows}\n")
    with pytest.raises(ConfigError, match="unknown coordinate reference system"):
        read_gnss(path)


def test_simulated_gnss_statistics():
    """10,000 fixes of a straight flight: the noise std within 5 % of sigma per axis, the
    outlier share and sizes as asked, dropouts empty, the lever arm rotated by the rig."""
    spec = GnssSpec(enabled=True, rate_hz=10.0, sigma_h=0.02, sigma_v=0.04,
                    antenna_in_rig=[0.0, 0.0, 0.1], bias=[0.01, -0.02, 0.03],
                    outlier_fraction=0.05, outlier_m=[1.0, 5.0], dropouts=[[100.0, 103.0]])
    yaw = np.pi / 2                                       # rig x axis points north

    def motion(times):
        R = np.tile(np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0],
                              [0, 0, 1.0]]), (len(times), 1, 1))
        return R, np.c_[0 * times, 5.0 * times, 20 + 0 * times]

    fixes = simulate_gnss(spec, motion, 0.0, 1003.0, np.random.default_rng(4))
    ts = fixes.timestamps
    assert 10030 - 31 <= len(ts) <= 10030 - 29          # 1003 s at 10 Hz less the 3 s gap
    assert not ((ts > 100.0) & (ts < 103.0)).any()
    assert np.abs(np.diff(ts) - 0.1)[np.diff(ts) < 1].max() < 1e-9
    assert np.allclose(fixes.enu_true, np.c_[0 * ts, 5.0 * ts, 20.1 + 0 * ts])
    err = fixes.enu - fixes.enu_true - spec.bias
    good = ~fixes.outlier
    std = err[good].std(axis=0)
    assert np.all(np.abs(std / [0.02, 0.02, 0.04] - 1) < 0.05), std
    assert 0.04 < fixes.outlier.mean() < 0.06
    size = np.linalg.norm(err[fixes.outlier], axis=1)
    assert size.min() > 0.8 and size.max() < 5.2
    with pytest.raises(ConfigError, match="outlier_m"):
        GnssSpec(outlier_m=[5.0, 1.0]).validate()


def test_geographic_exports():
    """GeoJSON: [lon, lat, ellipsoidal height] that map back to the ENU path; KML: lon,lat
    pairs clamped to the ground; the CRS table maps back too."""
    f = LocalTangentFrame(48.137, 11.575, 520.0)
    enu = np.c_[np.linspace(0, 100, 11), np.linspace(0, -50, 11), np.full(11, 30.0)]
    ts = np.arange(11) * 0.5
    doc = json.loads(geojson_text(f, enu, ts))
    coords = np.array(doc["features"][0]["geometry"]["coordinates"])
    back = f.enu_from_crs(coords[:, [1, 0, 2]])
    assert np.abs(back - enu).max() < 1e-3
    assert doc["features"][0]["properties"]["timestamps"] == ts.tolist()
    kml = kml_text(f, enu)
    assert "<coordinates>11.5750000000,48.1370000000 " in kml and "clampToGround" in kml
    table = crs_table_text(f, enu, ts, "EPSG:25832")
    xyz = np.loadtxt(table.splitlines())[:, 1:]
    assert np.abs(f.enu_from_crs(xyz, "EPSG:25832") - enu).max() < 1e-3


def _fd_error(cost, x: np.ndarray, jac: np.ndarray, h: float) -> float:
    """Largest difference (relative to max(1, |fd|)) between the analytic Jacobian `jac`
    (3 x 7, flat) of a pose-block cost at `x` and central differences along each ambient
    coordinate of the block."""
    J = jac.reshape(3, 7)
    worst = 0.0
    for k in range(7):
        d = np.zeros(7)
        d[k] = h
        rp, rm = np.zeros(3), np.zeros(3)
        cost.Evaluate([x + d], rp, None)
        cost.Evaluate([x - d], rm, None)
        fd = (rp - rm) / (2 * h)
        worst = max(worst, np.abs(fd - J[:, k]).max() / max(1.0, np.abs(fd).max()))
    return worst


def test_gnss_prior_cost_jacobian_against_finite_differences():
    """`GnssPriorCost` on 200 random poses and lever arms: the residual is w (p - g) / sigma
    with p = R^T (a - t), and the analytic Jacobian (ambient quaternion and translation)
    equals central differences to 1e-6 relative."""
    from mvba.ba.ceres_terms import quat_matrix
    from mvba.geo.priors import GnssPriorCost

    rng = np.random.default_rng(5)
    worst = 0.0
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        x = np.r_[q, rng.normal(scale=20, size=3)]
        a, g = rng.normal(scale=0.3, size=3), rng.normal(scale=20, size=3)
        sigma, w = rng.uniform(0.01, 0.05, 3), rng.uniform(0.3, 2.0)
        cost = GnssPriorCost(a, g, sigma, w)
        res, jac = np.zeros(3), [np.zeros(21)]
        assert cost.Evaluate([x.copy()], res, jac)
        R = quat_matrix(q)
        assert np.allclose(res, w * (R.T @ (a - x[4:]) - g) / sigma, atol=1e-9)
        worst = max(worst, _fd_error(cost, x, jac[0], 1e-6))
    assert worst < 1e-6, worst


def test_attitude_prior_cost_against_its_definition_and_finite_differences():
    """`AttitudePriorCost` on 200 random poses, rig offsets and INS attitudes up to 20 deg
    off: the residual is w log(enu_from_rig^T world_from_rig) / sigma with world_from_rig =
    R^T cam0_from_rig, and the analytic Jacobian equals central differences to 1e-6."""
    from mvba.ba.ceres_terms import quat_matrix
    from mvba.geo.priors import AttitudePriorCost
    from mvba.geometry import so3_exp, so3_log

    rng = np.random.default_rng(9)
    worst = 0.0
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        x = np.r_[q, rng.normal(scale=20, size=3)]
        A = so3_exp(rng.normal(size=3))
        world_from_rig = quat_matrix(q).T @ A
        obs = world_from_rig @ so3_exp(rng.normal(size=3) * np.radians(rng.uniform(0, 20)))
        sigma, w = np.radians(rng.uniform(0.01, 0.5)), rng.uniform(0.3, 2.0)
        cost = AttitudePriorCost(A, obs, sigma, w)
        res, jac = np.zeros(3), [np.zeros(21)]
        assert cost.Evaluate([x.copy()], res, jac)
        assert np.allclose(res, w * so3_log(obs.T @ world_from_rig) / sigma, atol=1e-9)
        worst = max(worst, _fd_error(cost, x, jac[0], 1e-7))
    assert worst < 1e-6, worst


def test_robust_alignment_to_gnss_recovers_the_frame_and_flags_outliers():
    """A curved 300-fix flight in a random map frame, fixes with 2 cm / 4 cm noise and 5 %
    outliers of 1-5 m: the alignment (Huber IRLS, 5-sigma rejection) recovers enu_from_map
    to 5 mm and its rotation within 4 sigma, flags every outlier and keeps >= 99 % of the
    good fixes."""
    from mvba.evaluation.alignment import Similarity
    from mvba.geo.priors import align_to_gnss
    from mvba.geometry import so3_exp, so3_log

    rng = np.random.default_rng(6)
    s = np.linspace(0, 1, 300)
    enu = np.c_[200 * np.sin(2 * s), 150 * (1 - np.cos(2 * s)), 40 + 5 * np.sin(9 * s)]
    true = Similarity(1.0, so3_exp(rng.normal(size=3)), rng.normal(scale=100, size=3))
    inv_R = true.R.T
    map_pts = (enu - true.t) @ inv_R.T                    # map_from_enu applied
    sig = np.tile([0.02, 0.02, 0.04], (len(s), 1))
    fixes = enu + rng.normal(size=enu.shape) * sig
    out = rng.random(len(s)) < 0.05
    d = rng.normal(size=(out.sum(), 3))
    fixes[out] += d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(1, 5, (out.sum(), 1))
    al = align_to_gnss(map_pts, fixes, sig)
    assert np.abs(al.enu_from_map.apply(map_pts) - enu).max() < 5e-3
    # the rotation error against its sigma from the inliers' information (centred positions)
    xc = enu[~out] - enu[~out].mean(0)
    X = np.array([[[0, -z, y], [z, 0, -x], [-y, x, 0]] for x, y, z in xc])
    H = np.einsum("kai,ka,kaj->ij", X, 1.0 / sig[~out] ** 2, X)
    omega = so3_log(al.enu_from_map.R @ true.R.T)
    assert np.all(np.abs(omega) < 4 * np.sqrt(np.diag(np.linalg.inv(H)))), omega
    assert not al.inlier[out].any() and al.inlier[~out].mean() >= 0.99
    assert 0.02 < al.rms_m < 0.06


def _georeferenced_case(tmp_path, outlier_frac: float = 0.05, calibration_known: bool = False):
    """A sparse model (make_sparse_model: poses noisy by 2e-4 rad / 1 cm) saved as a workspace
    in a random map frame, and gnss.csv of its true antenna path (the truth's world = ENU at
    Munich) with 2 cm / 4 cm noise and `outlier_frac` outliers of 1-5 m. `calibration_known`:
    the model's rig is the true one (else perturbed as make_sparse_model does)."""
    from mvba.evaluation.alignment import Similarity
    from mvba.evaluation.synthetic_model import make_sparse_model
    from mvba.geo.priors import antenna_positions
    from mvba.geo.transform import model_in_frame
    from mvba.geometry import so3_exp

    rng = np.random.default_rng(8)
    est, truth = make_sparse_model(seed=3, num_frames=40, num_points=300, step=2.0,
                                   **(dict(intrinsics_noise=0.0, rig_noise=(0.0, 0.0))
                                      if calibration_known else {}))
    map_from_world = Similarity(1.0, so3_exp(rng.normal(size=3)), rng.normal(scale=50, size=3))
    ws = model_in_frame(est, map_from_world).save(tmp_path / "ws")
    antenna = np.array([0.05, -0.02, 0.12])
    true_ant = antenna_positions(truth.rig_from_world_R, truth.rig_from_world_t, antenna)
    sig = np.tile([0.02, 0.02, 0.04], (len(true_ant), 1))
    fixes = true_ant + rng.normal(size=true_ant.shape) * sig
    out = rng.random(len(fixes)) < outlier_frac
    d = rng.normal(size=(out.sum(), 3))
    fixes[out] += d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(1, 5, (out.sum(), 1))
    frame = LocalTangentFrame(48.137, 11.575, 520.0)
    (tmp_path / "gnss.csv").write_text(format_gnss(est.timestamps, frame.crs_from_enu(fixes),
                                                   sig))
    return ws, est, truth, antenna, out


def test_georeference_puts_the_model_in_enu_within_its_pose_noise(tmp_path):
    """`mvba georeference` on the case above: the rig centres in ENU (no alignment to the
    truth) are as close to the truth as the best rigid alignment of the estimate allows
    (RMS between 1.0x and 1.5x that optimum), the outliers are flagged, the Sim(3) scale is
    within 0.2 % of 1, and the outputs load (model, GeoJSON, CRS table)."""
    from mvba.evaluation.alignment import umeyama
    from mvba.io.tum import read_tum
    from mvba.model import SparseModel
    from tests._cli import run_cli

    ws, est, truth, antenna, out = _georeferenced_case(tmp_path)
    rc, err = run_cli(["georeference", str(ws), "--gnss", str(tmp_path / "gnss.csv"),
                       "--antenna", ",".join(map(str, antenna)), "--crs", "EPSG:25832"])
    assert rc == 0, err
    geo = ws / "georeferenced"
    rep = json.loads((geo / "georeference.json").read_text())
    c_true = -np.einsum("fba,fb->fa", truth.rig_from_world_R, truth.rig_from_world_t)
    traj = read_tum(geo / "trajectory_enu.txt")
    o = rep["enu_origin"]                               # the first fix: into the truth's ENU
    origin = LocalTangentFrame(o["lat_deg"], o["lon_deg"], o["height_m"])
    c_geo = LocalTangentFrame(48.137, 11.575, 520.0).enu_from_crs(
        origin.crs_from_enu(traj.positions))
    err_geo = np.sqrt(np.mean(np.sum((c_geo - c_true) ** 2, axis=1)))
    c_est = -np.einsum("fba,fb->fa", est.rig_from_world_R, est.rig_from_world_t)
    best = umeyama(c_est, c_true, with_scale=False)
    err_best = np.sqrt(np.mean(np.sum((best.apply(c_est) - c_true) ** 2, axis=1)))
    assert err_best <= err_geo <= 1.5 * err_best, (err_geo, err_best)
    assert rep["outliers"]["count"] == int(out.sum())
    assert sorted(rep["outliers"]["timestamps"]) == sorted(est.timestamps[out].tolist())
    assert abs(rep["sim3_scale"] - 1) < 2e-3
    model = SparseModel.load(geo)
    assert np.allclose(-np.einsum("fba,fb->fa", model.rig_from_world_R, model.rig_from_world_t),
                       traj.positions, atol=1e-6)
    coords = json.loads((geo / "flight_path.geojson").read_text())["features"][0]
    assert len(coords["geometry"]["coordinates"]) == len(traj)
    assert (geo / "trajectory_epsg25832.txt").is_file() and (geo / "flight_path.kml").is_file()
    rc, err = run_cli(["georeference", str(ws), "--gnss", str(tmp_path / "gnss.csv")])
    assert rc == 1 and "already exists; pass --overwrite" in err


def test_georeference_bad_inputs_one_line(tmp_path):
    """A GNSS file on another clock, a bad --antenna, an unknown CRS: one line, exit 1 or 2,
    nothing written."""
    from tests._cli import run_cli

    ws, *_ = _georeferenced_case(tmp_path, outlier_frac=0.0)
    text = (tmp_path / "gnss.csv").read_text().splitlines()
    shifted = text[:2] + [f"{float(r.split(',')[0]) + 1000:.9f}," + r.split(",", 1)[1]
                          for r in text[2:]]
    (tmp_path / "late.csv").write_text("\n".join(shifted) + "\n")
    cases = [(["--gnss", str(tmp_path / "late.csv")], 1, "pass --time-offset"),
             (["--gnss", str(tmp_path / "gnss.csv"), "--antenna", "1,2"], 2, "three numbers"),
             (["--gnss", str(tmp_path / "gnss.csv"), "--crs", "EPSG:999999"], 1,
              "unknown coordinate reference system")]
    for extra, code, words in cases:
        rc, err = run_cli(["georeference", str(ws), *extra])
        assert rc == code and words in err, err
        assert len([ln for ln in err.splitlines() if ln.strip()]) == 1, err
        assert not (ws / "georeferenced").exists()


def test_point_covariance_map_against_finite_differences():
    """`point_covariance_map`: A = d reduce(Y, H retract(X, dx)) / d dx at 0 for 1,000 random
    homogeneous points (a tenth at infinity) and a random rigid H: central differences agree
    to 1e-6 relative."""
    from mvba.geo.transform import point_covariance_map
    from mvba.geometry import so3_exp
    from mvba.geometry.homogeneous import normalize_homogeneous
    from mvba.geometry.sphere import reduce, retract

    rng = np.random.default_rng(9)
    X = np.c_[rng.normal(scale=30, size=(1000, 3)), np.where(rng.random(1000) < 0.1, 0.0, 1.0)]
    X = normalize_homogeneous(X)
    H = np.eye(4)
    H[:3, :3], H[:3, 3] = so3_exp(rng.normal(size=3)), rng.normal(scale=40, size=3)
    A = point_covariance_map(X, H)
    Y = normalize_homogeneous(X @ H.T)
    h = 1e-6
    for k in range(3):
        d = np.zeros((len(X), 3))
        d[:, k] = h
        plus = reduce(Y, retract(X, d) @ H.T)
        minus = reduce(Y, retract(X, -d) @ H.T)
        fd = (plus - minus) / (2 * h)
        assert (np.abs(fd - A[:, :, k]) / np.maximum(1.0, np.abs(fd))).max() < 1e-6


def test_simulate_writes_gnss_of_the_true_antenna_path(tmp_path):
    """`mvba simulate` with `gnss.enabled`: gnss.csv reads back (mvba.geo.read_gnss) and,
    interpolated at the frame sets' times, lies within 5 sigma of the true rig centre plus
    the rotated lever arm; truth/gnss_truth.csv holds the true positions; the config without
    a gnss section writes no gnss.csv (sample folders stay up to date)."""
    from mvba.config import load_config
    from mvba.io.tum import read_tum
    from mvba.synthetic import SimulateConfig, simulate

    tiny = {"frames": 8, "seed": 11, "rig": {"width": 188, "height": 120},
            "world": {"ground_size": 512, "sky_size": 512, "facade_size": 256,
                      "mountain_texture_width": 1024},
            "trajectory": {"speed": 2.0}, "landmarks": {"count": 50, "sample_frames": 1},
            "render": {"threads": 1},
            "gnss": {"enabled": True, "rate_hz": 20.0, "antenna_in_rig": [0.1, 0.0, 0.2],
                     "attitude": True, "sigma_attitude_deg": 0.05}}
    seq = simulate(load_config(SimulateConfig, tiny, source="test"), tmp_path / "seq")
    g = read_gnss(seq / "gnss.csv", origin=LocalTangentFrame(48.137, 11.575, 520.0))
    gt = read_tum(seq / "groundtruth.txt")
    enu, sigma, valid = g.at(gt.timestamps, max_gap_s=0.11)
    assert valid[1:-1].all()
    want = gt.positions + np.einsum("fab,b->fa", gt.world_from_rig_R, [0.1, 0.0, 0.2])
    z = np.abs(enu[valid] - want[valid]) / sigma[valid]
    assert z.max() < 5 and 0.3 < np.sqrt(np.mean(z**2)) < 1.7     # noise of sigma, no bias
    from mvba.geometry import so3_log

    att, sig_att, ok = g.attitude_at(gt.timestamps, max_gap_s=0.11)    # INS attitude: the
    assert (ok == valid).all()                                        # rig's, within noise
    za = so3_log(np.swapaxes(gt.world_from_rig_R[ok], 1, 2) @ att[ok]) / sig_att[ok, None]
    assert np.abs(za).max() < 5 and 0.3 < np.sqrt(np.mean(za**2)) < 1.7
    truth = np.loadtxt(seq / "truth" / "gnss_truth.csv", delimiter=",", skiprows=2)
    assert np.allclose(truth[:, 0], g.timestamps) and (truth[:, 4] == 0).all()
    tiny.pop("gnss")
    seq2 = simulate(load_config(SimulateConfig, tiny, source="test"), tmp_path / "seq2")
    assert not (seq2 / "gnss.csv").exists()
    assert "gnss" not in (seq2 / "truth" / "simulate.yaml").read_text()


def test_georeference_from_exif_gps_of_the_images(tmp_path):
    """JPEGs named as the frame sets with EXIF GPS (written by Pillow: degrees/minutes/seconds
    rationals, altitude, GPSHPositioningError): `mvba georeference --gnss-images` uses them
    as fixes at the frame sets' times, the rig centres land within 3 cm of the truth; images
    without GPS are skipped, and a folder with fewer than three is a one-line error."""
    from PIL import Image

    from mvba.geo.priors import antenna_positions
    from mvba.io.tum import read_tum
    from tests._cli import run_cli

    ws, est, truth, antenna, _ = _georeferenced_case(tmp_path, outlier_frac=0.0)
    rng = np.random.default_rng(10)
    frame = LocalTangentFrame(48.137, 11.575, 520.0)
    ant = antenna_positions(truth.rig_from_world_R, truth.rig_from_world_t, antenna)
    llh = frame.crs_from_enu(ant + rng.normal(size=ant.shape) * [0.01, 0.01, 0.02])
    cam = tmp_path / "cam0"
    cam.mkdir()
    pixels = np.zeros((8, 8, 3), np.uint8)
    for k, (name, (la, lo, h)) in enumerate(zip(est.frame_names, llh)):
        exif = Image.Exif()
        if k != 5:                                      # one image without a position
            dms = lambda v: (float(int(v)), float(int(v * 60 % 60)), v * 3600 % 60)  # noqa: E731
            exif[0x8825] = {1: "N", 2: dms(la), 3: "E", 4: dms(lo), 5: b"\x00",
                            6: float(h), 31: 0.02}
        Image.fromarray(pixels).save(cam / f"{name}.jpg", exif=exif)
    rc, err = run_cli(["georeference", str(ws), "--gnss-images", str(cam), "--antenna",
                       ",".join(map(str, antenna))])
    assert rc == 0, err
    rep = json.loads((ws / "georeferenced" / "georeference.json").read_text())
    assert rep["fixes_in_file"] == len(est.frame_names) - 1     # frame 5: none
    # the count is of GNSS epochs (each fix once, at its own epoch): none is made for frame 5
    assert rep["frame_sets_with_fix"] == len(est.frame_names) - 1
    o = rep["enu_origin"]
    traj = read_tum(ws / "georeferenced" / "trajectory_enu.txt")
    c = frame.enu_from_crs(LocalTangentFrame(o["lat_deg"], o["lon_deg"], o["height_m"])
                           .crs_from_enu(traj.positions))
    c_true = -np.einsum("fba,fb->fa", truth.rig_from_world_R, truth.rig_from_world_t)
    assert np.sqrt(np.mean(np.sum((c - c_true) ** 2, axis=1))) < 0.03
    for p in sorted(cam.iterdir())[2:]:
        p.unlink()
    rc, err = run_cli(["georeference", str(ws), "--gnss-images", str(cam), "--out",
                       str(tmp_path / "geo2")])
    assert rc == 1 and "carry an EXIF GPS position" in err and len(err.strip().splitlines()) == 1


def test_rotation_sigma_of_the_alignment_against_monte_carlo():
    """The worst-axis rotation sigma of a rigid GNSS alignment equals the spread of the
    alignment's rotation over 300 noise draws (within 15 %), for a well-spread and a
    nearly straight path; collinear fixes give inf (their roll about the line is free)."""
    from mvba.geo.priors import align_to_gnss, rotation_sigma_deg
    from mvba.geometry import so3_log

    rng = np.random.default_rng(11)
    for shape in ([20.0, 10.0, 3.0], [5.0, 0.3, 0.1]):
        p = rng.normal(size=(40, 3)) * shape
        sig = np.tile([0.02, 0.02, 0.04], (40, 1))
        omegas = [so3_log(align_to_gnss(p, p + rng.normal(size=p.shape) * sig, sig)
                          .enu_from_map.R) for _ in range(300)]
        mc = np.degrees(np.sqrt(np.linalg.eigvalsh(np.cov(np.array(omegas).T))[-1]))
        assert 0.85 < rotation_sigma_deg(p, sig) / mc < 1.15, (shape, mc)
    line = np.c_[np.linspace(0, 5, 30), np.zeros((30, 2))]
    assert rotation_sigma_deg(line, np.full((30, 3), 0.02)) == float("inf")


def test_georeference_joins_map_segments_through_the_fixes(tmp_path):
    """A flight split by a gap into two map segments, each in its own random datum (the
    model holds frame sets 0-14, report.json's segments frame sets 25-39): both land in the
    one ENU frame, each as close to the truth as the best rigid alignment of that segment
    allows (RMS within 1.0-1.6x), and the gap is reported (frame sets 15-24)."""
    from mvba.evaluation.alignment import Similarity, umeyama
    from mvba.geometry import matrix_to_quat, so3_exp
    from mvba.io.tum import read_tum
    from mvba.model import SparseModel
    from tests._cli import run_cli

    ws, est, truth, antenna, _ = _georeferenced_case(tmp_path, outlier_frac=0.0)
    model = SparseModel.load(ws)
    second = np.arange(25, 40)
    R2, t2 = model.rig_from_world_R[second], model.rig_from_world_t[second]
    model.rig_from_world_R[15:] = np.nan
    model.rig_from_world_t[15:] = np.nan
    model.keyframes = model.keyframes[model.keyframes < 15]
    keep = model.obs_frame < 15
    model.obs_frame, model.obs_camera = model.obs_frame[keep], model.obs_camera[keep]
    model.obs_point, model.obs_pixel = model.obs_point[keep], model.obs_pixel[keep]
    model.save(ws)
    other = Similarity(1.0, so3_exp([0.3, -1.2, 2.0]), np.array([7.0, -3.0, 11.0]))
    R_wr, c = other.apply_world_from_rig(np.swapaxes(R2, 1, 2),
                                         -np.einsum("fba,fb->fa", R2, t2))
    q = matrix_to_quat(R_wr)
    rows = [[int(f), *c[i], *q[i]] for i, f in enumerate(second)]
    (ws / "report.json").write_text(json.dumps({"segments": [
        {"segment": 0, "kept": True, "in_model": True},
        {"segment": 1, "kept": True, "in_model": False, "world_from_rig": rows}]}))
    rc, err = run_cli(["georeference", str(ws), "--gnss", str(tmp_path / "gnss.csv"),
                       "--antenna", ",".join(map(str, antenna))])
    assert rc == 0, err
    geo = ws / "georeferenced"
    rep = json.loads((geo / "georeference.json").read_text())
    assert rep["segments_joined"] == 2 and rep["other_segments"][0]["georeferenced"]
    (gap,) = rep["gaps"]
    assert (gap["last_frame"], gap["first_frame"], gap["frame_sets_unregistered"]) == (14, 25, 10)
    assert gap["duration_s"] == pytest.approx(est.timestamps[25] - est.timestamps[14])
    traj = read_tum(geo / "trajectory_enu.txt")
    assert np.allclose(traj.timestamps, est.timestamps[np.r_[0:15, 25:40]])
    o = rep["enu_origin"]
    c_geo = LocalTangentFrame(48.137, 11.575, 520.0).enu_from_crs(
        LocalTangentFrame(o["lat_deg"], o["lon_deg"], o["height_m"]).crs_from_enu(
            traj.positions))
    c_true = -np.einsum("fba,fb->fa", truth.rig_from_world_R, truth.rig_from_world_t)
    c_est = -np.einsum("fba,fb->fa", est.rig_from_world_R, est.rig_from_world_t)
    for rows_geo, frames in ((slice(0, 15), np.arange(15)), (slice(15, 30), second)):
        err_geo = np.sqrt(np.mean(np.sum((c_geo[rows_geo] - c_true[frames]) ** 2, axis=1)))
        best = umeyama(c_est[frames], c_true[frames], with_scale=False)
        err_best = np.sqrt(np.mean(np.sum((best.apply(c_est[frames]) - c_true[frames]) ** 2,
                                          axis=1)))
        assert err_best <= err_geo <= 1.6 * err_best, (err_geo, err_best)


def test_ins_attitude_columns_in_both_conventions(tmp_path):
    """gnss.csv attitude columns: REP-103 roll,pitch,yaw (ENU) and aerospace
    roll,pitch,heading (NED, body forward-right-down) read to the same rotations (roll equal,
    pitch negated, yaw = 90 deg - heading); angles round-trip through `attitude_angles` over
    1,000 random rotations; attitudes far from the origin carry the change of the local ENU
    frame (1 km east of the origin: 1.57e-4 rad of tilt and 1.75e-4 rad of meridian
    convergence, 2.35e-4 rad in all); bad attitude rows are one-line errors."""
    from mvba.geo.gnss import attitude_angles, attitude_matrix
    from mvba.geometry import so3_exp, so3_log

    rng = np.random.default_rng(2)
    R = so3_exp(rng.normal(size=(1000, 3)))
    assert np.abs(attitude_matrix(*attitude_angles(R).T) - R).max() < 1e-12
    r, p, y = attitude_angles(R[:5]).T
    frame = LocalTangentFrame(48.137, 11.575, 520.0)
    llh = frame.crs_from_enu(np.c_[np.linspace(0, 1000, 5), np.zeros(5), np.zeros(5)])
    head = "timestamp,lat,lon,height,roll,pitch,"
    rows = [f"{k}.0,{la:.10f},{lo:.10f},{h:.4f}" for k, (la, lo, h) in enumerate(llh)]
    a = tmp_path / "a.csv"
    a.write_text(head + "yaw,sigma_att\n" + "".join(
        f"{row},{r[k]},{p[k]},{y[k]},0.02\n" for k, row in enumerate(rows)))
    b = tmp_path / "b.csv"
    b.write_text(head + "heading\n" + "".join(
        f"{row},{r[k]},{-p[k]},{90 - y[k]}\n" for k, row in enumerate(rows)))
    ga, gb = read_gnss(a), read_gnss(b)
    assert np.abs(ga.enu_from_rig_R - gb.enu_from_rig_R).max() < 1e-9
    assert np.allclose(ga.sigma_att_rad, np.radians(0.02))
    assert np.allclose(gb.sigma_att_rad, np.radians(0.1))                  # the default
    conv = np.linalg.norm(so3_log(ga.enu_from_rig_R @ np.swapaxes(R[:5], 1, 2)), axis=1)
    assert conv[0] < 1e-12 and 2.2e-4 < conv[-1] < 2.5e-4, conv     # 1 km / (R cos(lat))
    c = tmp_path / "c.csv"
    c.write_text(head + "yaw\n" + f"{rows[0]},0,95,0\n{rows[1]},0,0,0\n")
    with pytest.raises(InputError, match=r"fix 1 .*\|pitch\| <= 90"):
        read_gnss(c)
    c.write_text("timestamp,lat,lon,height,roll,yaw\n" + f"{rows[0]},0,0\n{rows[1]},0,0\n")
    with pytest.raises(InputError, match="roll,pitch,yaw"):
        read_gnss(c)


def test_alignment_with_ins_attitude_fixes_a_straight_segment():
    """A straight 5 m segment (positions alone leave its roll free): with INS attitudes of
    0.05 deg and 5 % attitude outliers of 2-5 deg, the alignment's rotation error over 300 draws
    has the spread its rotation sigma predicts (within 20 %), never beyond 5 sigma, and the
    outliers are flagged."""
    from mvba.geo.priors import align_to_gnss_ins
    from mvba.geometry import so3_exp, so3_log

    rng = np.random.default_rng(3)
    K = 30
    s = np.linspace(0, 5, K)
    enu_from_rig = so3_exp(rng.normal(scale=0.05, size=(K, 3)))
    enu_ant = np.c_[s, 0.01 * s, np.full(K, 8.0)]
    map_from_enu = so3_exp(rng.normal(size=3))
    map_ant = enu_ant @ map_from_enu.T + rng.normal(scale=20, size=3)
    sig, sa = np.tile([0.02, 0.02, 0.04], (K, 1)), np.full(K, np.radians(0.05))
    errs, flagged, predicted = [], [], None
    for _ in range(300):
        att = so3_exp(rng.normal(size=(K, 3)) * sa[:, None]) @ enu_from_rig
        out = rng.random(K) < 0.05
        d = rng.normal(size=(out.sum(), 3))
        d *= np.radians(rng.uniform(2, 5, (len(d), 1))) / np.linalg.norm(d, axis=1, keepdims=True)
        att[out] = so3_exp(d) @ att[out]
        al = align_to_gnss_ins(map_ant, enu_ant + rng.normal(size=(K, 3)) * sig, sig,
                               map_from_enu @ enu_from_rig, att, sa)
        errs.append(so3_log(al.enu_from_map.R @ map_from_enu))
        flagged.append(bool((~al.attitude_inlier[out]).all()) and al.attitude_inlier[~out].all())
        predicted = al.rotation_sigma_deg
    errs = np.degrees(np.array(errs))
    spread = np.sqrt(np.linalg.eigvalsh(np.cov(errs.T))[-1])
    assert 0.8 < predicted / spread < 1.2, (predicted, spread)
    assert np.abs(errs).max() < 5 * predicted and all(flagged)


def test_georeference_adjust_puts_the_fixes_into_the_bundle_adjustment(tmp_path):
    """`--adjust`: the model of the case above with the true calibration (poses noisy by 1 cm
    / 2e-4 rad, points by 2 cm, reprojections of the truth with 0.5 px noise) bundle-adjusted
    with the fixes as position priors and no frame held: the keyframe centres land closer to
    the truth than the rigid alignment puts them (at most 0.7x its RMS, 2.07 -> 1.25 cm
    measured; within 0.5-2x the 0.8 cm the fixes give the datum) without any alignment to
    the truth; the outliers of the rigid step carry no prior."""
    from mvba.io.tum import read_tum
    from tests._cli import run_cli

    ws, est, truth, antenna, out = _georeferenced_case(tmp_path, calibration_known=True)
    errs = {}
    for flag in ([], ["--adjust"]):
        rc, err = run_cli(["georeference", str(ws), "--gnss", str(tmp_path / "gnss.csv"),
                           "--antenna", ",".join(map(str, antenna)), "--overwrite", *flag])
        assert rc == 0, err
        geo = ws / "georeferenced"
        rep = json.loads((geo / "georeference.json").read_text())
        o = rep["enu_origin"]
        traj = read_tum(geo / "trajectory_enu.txt")
        c_geo = LocalTangentFrame(48.137, 11.575, 520.0).enu_from_crs(
            LocalTangentFrame(o["lat_deg"], o["lon_deg"], o["height_m"]).crs_from_enu(
                traj.positions))
        c_true = -np.einsum("fba,fb->fa", truth.rig_from_world_R, truth.rig_from_world_t)
        errs[bool(flag)] = np.sqrt(np.mean(np.sum((c_geo - c_true) ** 2, axis=1)))
        assert rep["priors_in_adjustment"] is bool(flag)
    assert rep["frame_sets_with_prior"] == len(est.keyframes) - int(out[est.keyframes].sum())
    # the datum floor: 38 fixes of 2/2/4 cm fix the mean position to 0.8 cm (3D, 1 sigma)
    assert errs[True] <= 0.7 * errs[False] and 0.004 < errs[True] < 0.016, errs


@pytest.mark.slow
def test_gnss_priors_in_the_incremental_solver_put_the_map_in_enu(tmp_path):
    """`mvba reconstruct` with `gnss: {path, antenna_in_rig}` on a geometric 600-frame-set
    flight (35 m, 34 keyframes) with fixes of 2 / 4 cm at 10 Hz and 5 % outliers of 1-5 m:
    the map is moved into ENU once the fixes fix its orientation, every GNSS epoch's fix
    enters once (combined into its keyframe's prior), the outliers' none; the frame sets are
    within 2 cm RMS of the truth in ENU without any alignment (measured 1.22 cm, max 2.0 cm
    with the keyframes' own fixes only; the fixes' datum alone ~0.9 cm), and the
    trajectory's shape is no worse than without the fixes (SE(3) ATE 0.58 vs 0.78 cm)."""
    from mvba.geo.incremental import GnssPriorConfig
    from mvba.io.tum import read_tum
    from mvba.reconstruction import ReconstructConfig, reconstruct
    from mvba.synthetic.observations import ObservationConfig, simulate_observations
    from mvba.synthetic.trajectories import make_trajectory

    cfg = ObservationConfig(frames=600, seed=3)
    paths = simulate_observations(cfg).write(tmp_path / "seq")
    traj = make_trajectory(cfg.trajectory, cfg.frames, cfg.rate_hz)
    spec = GnssSpec(enabled=True, outlier_fraction=0.05)
    fx = simulate_gnss(spec, traj.world_from_rig_at, float(traj.timestamps[0]),
                       float(traj.timestamps[-1]), np.random.default_rng(4))
    frame = LocalTangentFrame(*spec.origin)
    (tmp_path / "gnss.csv").write_text(gnss_csv(spec, fx))
    reps = {}
    for name, g in (("plain", GnssPriorConfig()),
                    ("gnss", GnssPriorConfig(path=str(tmp_path / "gnss.csv"),
                                             antenna_in_rig=[0.0, 0.0, 0.1]))):
        ws = reconstruct(ReconstructConfig(gnss=g), paths["tracks"], paths["rig"],
                         tmp_path / name, groundtruth=paths["groundtruth"])
        reps[name] = json.loads((ws / "report.json").read_text())
    gp = reps["gnss"]["gnss_priors"]
    kf = reps["gnss"]["counts"]["keyframes"]
    assert reps["plain"]["gnss_priors"] is None and gp["georeferenced"]
    # every GNSS epoch within the flight enters once (carried to its keyframe), the outliers
    # rejected (listed by the frame set at or before them)
    inside = (fx.timestamps >= traj.timestamps[0]) & (fx.timestamps <= traj.timestamps[-1])
    out = inside & fx.outlier
    hit = set((np.searchsorted(traj.timestamps, fx.timestamps[out], side="right") - 1).tolist())
    assert kf > 20 and out.sum() >= 5
    assert inside.sum() - 3 <= gp["priors"] + gp["fixes_rejected"] <= inside.sum()
    assert out.sum() - 1 <= gp["fixes_rejected"] <= out.sum() + 1
    assert set(gp["fixes_rejected_frames"]) <= hit
    o = gp["enu_origin"]
    tr = read_tum(tmp_path / "gnss" / "trajectory.txt")
    c = frame.enu_from_crs(LocalTangentFrame(o["lat_deg"], o["lon_deg"], o["height_m"])
                           .crs_from_enu(tr.positions))
    gt = read_tum(paths["groundtruth"])
    idx = np.clip(np.searchsorted(gt.timestamps, tr.timestamps - 1e-5), 0, len(gt) - 1)
    err = np.linalg.norm(c - gt.positions[idx], axis=1)
    assert 0.003 < np.sqrt(np.mean(err ** 2)) < 0.02 and err.max() < 0.04, err
    ate = {k: r["evaluation"]["ate_rmse_m"] for k, r in reps.items()}
    assert ate["gnss"] <= 1.2 * ate["plain"], ate


@pytest.mark.slow
def test_ins_attitude_priors_in_the_incremental_solver(tmp_path):
    """`mvba reconstruct` with a gnss.csv carrying INS attitudes (0.05 deg per axis, 5 %
    outliers of 2-10 deg and 1-5 m) on a geometric 300-frame-set flight (~17 m, nearly
    straight, 17 keyframes): with the defaults (attitude priors, every GNSS epoch's fix and
    attitude carried to its keyframe) the map goes into ENU after 2 keyframes, each kind of
    prior counts every epoch but the outliers, and the rig's orientation lands
    closer to the truth than with the keyframes' own fixes and no attitudes (no alignment to
    the truth in either), and within 0.03 deg RMS (the fused INS: ~0.087 deg / sqrt(17) per
    keyframe plus the map's own error); positions within 2 cm RMS."""
    from mvba.geo.incremental import GnssPriorConfig
    from mvba.geometry import rotation_angle
    from mvba.io.tum import read_tum
    from mvba.reconstruction import ReconstructConfig, reconstruct
    from mvba.synthetic.observations import ObservationConfig, simulate_observations
    from mvba.synthetic.trajectories import make_trajectory

    cfg = ObservationConfig(frames=300, seed=5)
    paths = simulate_observations(cfg).write(tmp_path / "seq")
    traj = make_trajectory(cfg.trajectory, cfg.frames, cfg.rate_hz)
    spec = GnssSpec(enabled=True, attitude=True, outlier_fraction=0.05)
    fx = simulate_gnss(spec, traj.world_from_rig_at, float(traj.timestamps[0]),
                       float(traj.timestamps[-1]), np.random.default_rng(6))
    frame = LocalTangentFrame(*spec.origin)
    (tmp_path / "gnss.csv").write_text(gnss_csv(spec, fx))
    gt = read_tum(paths["groundtruth"])
    errors, reports = {}, {}
    for name, extra in (("keyframe fixes", dict(use_attitude=False, all_fixes=False)),
                        ("defaults", {})):
        g = GnssPriorConfig(path=str(tmp_path / "gnss.csv"), antenna_in_rig=[0.0, 0.0, 0.1],
                            **extra)
        ws = reconstruct(ReconstructConfig(gnss=g, plots=False), paths["tracks"],
                         paths["rig"], tmp_path / name.replace(" ", "_"))
        rep = json.loads((ws / "report.json").read_text())["gnss_priors"]
        tr = read_tum(ws / "trajectory.txt")
        o = rep["enu_origin"]
        c = frame.enu_from_crs(LocalTangentFrame(o["lat_deg"], o["lon_deg"], o["height_m"])
                               .crs_from_enu(tr.positions))
        idx = np.clip(np.searchsorted(gt.timestamps, tr.timestamps - 1e-5), 0, len(gt) - 1)
        ang = np.degrees(rotation_angle(np.swapaxes(gt.world_from_rig_R[idx], 1, 2)
                                        @ tr.world_from_rig_R))
        pos = np.linalg.norm(c - gt.positions[idx], axis=1)
        errors[name] = (np.sqrt(np.mean(pos ** 2)), np.sqrt(np.mean(ang ** 2)))
        reports[name] = rep
    rep, n_out = reports["defaults"], int(fx.outlier.sum())
    assert n_out >= 5
    assert rep["georeferenced"] and rep["georeferenced_after_keyframes"] <= 3
    assert reports["keyframe fixes"]["attitude_priors"] == 0
    # every GNSS epoch within the flight enters once, the outliers rejected (listed by the
    # frame set at or before them)
    inside = (fx.timestamps >= gt.timestamps[0]) & (fx.timestamps <= gt.timestamps[-1])
    out = inside & fx.outlier
    hit = set((np.searchsorted(gt.timestamps, fx.timestamps[out], side="right") - 1).tolist())
    for kind, rej in (("priors", "fixes_rejected"), ("attitude_priors", "attitudes_rejected")):
        assert inside.sum() - 3 <= rep[kind] + rep[rej] <= inside.sum(), rep
        assert out.sum() - 1 <= rep[rej] <= out.sum() + 1, (rep[rej], out.sum())
        assert set(rep[rej + "_frames"]) <= hit, (rep[rej + "_frames"], hit)
    (_, a_kf), (p_all, a_all) = errors["keyframe fixes"], errors["defaults"]
    assert a_all < a_kf and a_all < 0.03, errors
    assert 0.002 < p_all < 0.02, errors


def test_colmap_export_of_an_enu_model_carries_its_origin(tmp_path):
    """`mvba export --format colmap` of a georeferenced model writes georeference.json beside
    the COLMAP files: `ecef_from_world` maps every exported image's rig centre (read back with
    pycolmap) to the ECEF position pyproj gives for the same ENU point's WGS84 coordinates
    (to 1 mm over the 80 m path), its columns are the ellipsoid's east / up at the origin
    (1e-12); an export of the un-georeferenced workspace has none."""
    import pycolmap

    from mvba.geo.frames import crs_transformer
    from tests._cli import run_cli

    ws, est, truth, antenna, out = _georeferenced_case(tmp_path)
    rc, err = run_cli(["georeference", str(ws), "--gnss", str(tmp_path / "gnss.csv"),
                       "--antenna", ",".join(map(str, antenna))])
    assert rc == 0, err
    for src, name in ((ws / "georeferenced", "geo"), (ws, "plain")):
        rc, err = run_cli(["export", str(src), "--format", "colmap", "--out",
                           str(tmp_path / name)])
        assert rc == 0, err
    assert not (tmp_path / "plain" / "georeference.json").exists()
    side = json.loads((tmp_path / "geo" / "georeference.json").read_text())
    T = np.array(side["ecef_from_world"])
    o = side["enu_origin"]
    frame = LocalTangentFrame(o["lat_deg"], o["lon_deg"], o["height_m"])
    rec = pycolmap.Reconstruction(str(tmp_path / "geo"))
    c = np.array([im.projection_center() for im in rec.images.values()])   # world = ENU
    assert len(c) >= 20 and np.ptp(c, axis=0).max() > 50
    llh = frame.crs_from_enu(c)
    x, y, z = crs_transformer("EPSG:4979", "EPSG:4978").transform(llh[:, 1], llh[:, 0], llh[:, 2])
    ecef = np.stack([x, y, z], axis=1)
    np.testing.assert_allclose(c @ T[:3, :3].T + T[:3, 3], ecef, rtol=0, atol=1e-3)
    assert side["ecef_crs"] == "EPSG:4978"
    # independently: the columns are east and up of the ellipsoid at the origin
    la, lo = np.radians(o["lat_deg"]), np.radians(o["lon_deg"])
    np.testing.assert_allclose(T[:3, 0], [-np.sin(lo), np.cos(lo), 0.0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo),
                                          np.sin(la)], atol=1e-12)


def _enu_workspace_and_sequence(tmp_path, model, truth):
    """(workspace, sequence folder) for compare-batch of `_enu_workspace_case`'s `model`: the
    model saved, and a sequence whose truth names the rendered ENU origin, with the truth's
    trajectory as groundtruth.txt."""
    from mvba.geometry import matrix_to_quat
    from mvba.io.tum import Trajectory, write_tum

    ws = model.save(tmp_path / "ws")
    seq = tmp_path / "seq"
    (seq / "truth").mkdir(parents=True)
    (seq / "truth" / "simulate.yaml").write_text(
        "gnss:\n  enabled: true\n  origin: [48.137, 11.575, 520.0]\n")
    Rw = np.swapaxes(truth.rig_from_world_R, 1, 2)
    write_tum(seq / "groundtruth.txt", Trajectory(
        model.timestamps, -np.einsum("fab,fb->fa", Rw, truth.rig_from_world_t),
        matrix_to_quat(Rw)))
    return ws, seq


def _enu_workspace_case(tmp_path, attitude: bool = False):
    """`make_sparse_model`'s 40-frame-set flight (poses noisy by 1 cm / 2e-4 rad, calibration
    perturbed) as `mvba reconstruct` with `gnss:` leaves it: in the ENU frame of the first fix
    (meta ``enu_origin``, the config's ``gnss``), with gnss.csv of the true antenna path (the
    truth's world = ENU at Munich), 2 cm / 4 cm noise, 3 outliers of 1-5 m (frames 4, 7, 16)
    and, with `attitude`, INS attitudes of 0.05 deg. Returns (model, true centres in the
    model's ENU (F, 3), truth rotations there (F, 3, 3), outlier frames, the truth)."""
    from mvba.config import to_dict
    from mvba.evaluation.alignment import umeyama
    from mvba.evaluation.synthetic_model import make_sparse_model
    from mvba.geo.gnss import attitude_angles
    from mvba.geo.incremental import GnssPriorConfig
    from mvba.geo.priors import antenna_positions
    from mvba.geo.transform import model_in_frame
    from mvba.geometry import so3_exp

    rng = np.random.default_rng(8)
    est, truth = make_sparse_model(seed=3, num_frames=40, num_points=300, step=2.0)
    antenna = np.array([0.05, -0.02, 0.12])
    true_ant = antenna_positions(truth.rig_from_world_R, truth.rig_from_world_t, antenna)
    sig = np.tile([0.02, 0.02, 0.04], (len(true_ant), 1))
    fixes = true_ant + rng.normal(size=true_ant.shape) * sig
    out = np.array([4, 7, 16])
    d = rng.normal(size=(len(out), 3))
    fixes[out] += d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(1, 5, (3, 1))
    munich = LocalTangentFrame(48.137, 11.575, 520.0)
    llh = munich.crs_from_enu(fixes)
    rpy = sig_att = None
    if attitude:
        noise = so3_exp(rng.normal(scale=np.radians(0.05), size=(len(fixes), 3)))
        local = np.swapaxes(munich.enu_from_local_enu_R(llh[:, 0], llh[:, 1]), 1, 2)
        rpy = attitude_angles(local @ np.swapaxes(truth.rig_from_world_R, 1, 2) @ noise)
        sig_att = np.full(len(fixes), 0.05)
    (tmp_path / "gnss.csv").write_text(format_gnss(est.timestamps, llh, sig, rpy, sig_att))
    f0 = read_gnss(tmp_path / "gnss.csv").frame
    probe = np.array([[0.0, 0, 0], [100, 0, 0], [0, 100, 0], [0, 0, 100]])
    enu0_from_truth = umeyama(probe, f0.enu_from_crs(munich.crs_from_enu(probe)),
                              with_scale=False)
    model = model_in_frame(est, enu0_from_truth)
    gnss = GnssPriorConfig(path=str(tmp_path / "gnss.csv"), antenna_in_rig=antenna.tolist())
    model.meta = dict(model.meta or {}, world_frame=f0.world_frame_name(),
                      enu_origin=f0.to_dict(), gauge="GNSS priors (no pose held)",
                      config={"gnss": to_dict(gnss)})
    c_true = enu0_from_truth.apply(
        -np.einsum("fba,fb->fa", truth.rig_from_world_R, truth.rig_from_world_t))
    R_true = truth.rig_from_world_R @ enu0_from_truth.R.T
    return model, c_true, R_true, out, truth


def _centres(model) -> np.ndarray:
    return -np.einsum("fba,fb->fa", model.rig_from_world_R, model.rig_from_world_t)


def test_ceres_batch_takes_the_workspace_gnss_priors_and_holds_no_frame(tmp_path):
    """compare-batch's calibrating Ceres batch on a workspace reconstructed with GNSS priors
    (the case above): the priors enter and no frame set is held (the first keyframe moves);
    the keyframe centres land within 0.3-1.6 cm RMS of the truth in ENU without any
    alignment (1.03 cm measured; the start 1.77 cm; the 37 fixes' datum alone ~0.8 cm), the
    three outlier fixes are rejected and no other; the covariance (prior rows included) is
    absolute: the errors are 0.4-2x their sigma; Ceres' final cost is numpy's of the
    reprojections plus the prior rows. With `gnss_priors: false` the first
    keyframe is held where it was, as for a workspace without GNSS, bit for bit."""
    from dataclasses import replace

    from mvba.ba.colmap_batch import CeresBatchConfig, run_ceres_batch

    model, c_true, _, out, _ = _enu_workspace_case(tmp_path)
    kf = model.keyframes
    free = CeresBatchConfig(rig_prior="none")  # rig.yaml perturbed, no sigma blocks: calibrate
    res = run_ceres_batch(model, free)
    geo = res.georeference
    assert res.summary.datum_frame is None and "GNSS" in res.summary.gauge
    assert geo["fixes_rejected_frames"] == out.tolist() and geo["position_priors"] == 37
    assert geo["position_priors_beyond_reject_k"] == 0 and geo["attitude_priors"] == 0
    c0, c = _centres(model)[kf], _centres(res.model)[kf]
    assert np.linalg.norm(c[0] - c0[0]) > 1e-3                  # the datum keyframe is free
    err = np.linalg.norm(c - c_true[kf], axis=1)
    start = np.sqrt(np.mean(np.linalg.norm(c0 - c_true[kf], axis=1) ** 2))
    rms = np.sqrt(np.mean(err ** 2))
    assert 0.003 < rms < 0.016 and rms < 0.8 * start, (rms, start)
    # absolute sigmas: the centre's covariance is the v block (dc = -R^T v)
    sigma = np.sqrt(np.trace(res.model.pose_cov[kf][:, 3:, 3:], axis1=1, axis2=2))
    assert np.all(sigma > 0.002) and 0.4 < np.sqrt(np.mean((err / sigma) ** 2)) < 2.0
    assert res.model.meta["enu_origin"] == model.meta["enu_origin"]
    # Ceres' final cost is the reprojections' plus the priors' as numpy evaluates them (the
    # rows of the covariance: same weights and Huber kernel)
    from mvba.ba.colmap_batch import _a_priori_sigma0, robust_cost
    from mvba.geo.batch import batch_gnss_priors

    pri = batch_gnss_priors(model, res.handover.frames,
                            _a_priori_sigma0(model, res.handover.used_per_camera))
    rows, prior_cost = pri.terms(res.model, np.zeros(model.num_frames, int))
    assert len(rows) == 37 and prior_cost > 0
    cost = robust_cost(res.model, res.handover, CeresBatchConfig()) + prior_cost
    assert abs(cost - res.summary.final_cost) < 1e-9 * res.summary.final_cost
    # the fixes gone: a one-line error naming the file and what to do
    gone = dict(model.meta, config={"gnss": dict(model.meta["config"]["gnss"],
                                                 path=str(tmp_path / "nope.csv"))})
    with pytest.raises(InputError, match=r"nope.csv: not found.*gnss_priors: false"):
        run_ceres_batch(replace(model, meta=gone), CeresBatchConfig())
    # off: the first keyframe held, the same as the model without its GNSS meta (one thread:
    # multi-threaded Ceres is not reproducible bit for bit)
    held = run_ceres_batch(model, replace(free, gnss_priors=False, num_threads=1))
    plain = run_ceres_batch(replace(model, meta={}), replace(free, num_threads=1))
    assert held.georeference is None and held.summary.datum_frame == kf[0]
    assert np.allclose(held.model.rig_from_world_t[kf[0]], model.rig_from_world_t[kf[0]],
                       rtol=0, atol=1e-9)           # (the hand-over's origin shift: 1e-15 m)
    for a, b in ((held.model.rig_from_world_R, plain.model.rig_from_world_R),
                 (held.model.rig_from_world_t, plain.model.rig_from_world_t),
                 (held.pose_cov, plain.pose_cov)):
        assert np.array_equal(a, b, equal_nan=True)


def test_batch_gnss_prior_rows_against_finite_differences():
    """The prior rows of the batch's numpy linearisation (`BatchGnssPriors.terms`): on 100
    random poses, lever arms, fixes and INS attitudes up to 20 deg off, each residual is its
    definition (w (R^T (a - t) - g) / sigma; w log(obs^T R^T) / sigma) and its Jacobian in
    mvba's left tangent [omega, v] of rig_from_world equals central differences of
    ``exp(xi) T`` to 1e-6 (residuals inside the Huber kernel)."""
    from types import SimpleNamespace

    from mvba.geo.batch import BatchGnssPriors
    from mvba.geometry import Rigid3, so3_exp, so3_log

    rng = np.random.default_rng(12)
    worst = 0.0
    for _ in range(100):
        T = Rigid3.exp(np.r_[rng.normal(size=3), rng.normal(scale=20, size=3)])
        R, t = T.rotation_matrix, np.asarray(T.translation)
        a = rng.normal(scale=0.3, size=3)
        sig = rng.uniform(0.01, 0.05, 3)
        g = R.T @ (a - t) + rng.normal(size=3) * sig
        obs = R.T @ so3_exp(rng.normal(size=3) * np.radians(rng.uniform(0, 20)))
        s_att = np.radians(20.0)
        pri = BatchGnssPriors(None, a, {0: (g, sig)}, {0: (obs, s_att)}, 1e6, 5.0, 0.5, 1, [],
                              1, [], "")

        def rows(R_, t_, pri=pri):
            m = SimpleNamespace(rig_from_world_R=R_[None], rig_from_world_t=t_[None])
            return pri.terms(m, np.array([0]))[0]

        (_, Jp, rp), (_, Ja, ra) = rows(R, t)
        assert np.allclose(rp, 0.5 * (R.T @ (a - t) - g) / sig, atol=1e-9)
        assert np.allclose(ra, 0.5 * so3_log(obs.T @ R.T) / s_att, atol=1e-9)
        for k in range(6):
            d = np.zeros(6)
            d[k] = 1e-6
            fd = []
            for sgn in (1, -1):
                Tp = Rigid3.exp(sgn * d) @ T
                fd.append(rows(Tp.rotation_matrix, np.asarray(Tp.translation)))
            for j, J in ((0, Jp), (1, Ja)):
                num = (fd[0][j][2] - fd[1][j][2]) / 2e-6
                worst = max(worst, np.abs(num - J[:, k]).max() / max(1.0, np.abs(num).max()))
    assert worst < 1e-6, worst


def test_compare_batch_reports_the_georeferenced_batch_and_absolute_errors(tmp_path, capsys):
    """`mvba compare-batch` of the case above with INS attitudes (0.05 deg), the sequence's
    truth/simulate.yaml naming the truth's ENU origin: comparison.json's Ceres batch says it
    was georeferenced (40 position and 40 attitude priors, the 3 outlier fixes rejected),
    and the absolute errors in ENU without alignment are the ones computed here from the
    truth (to 1e-9), the batch's within 0.3-1.6 cm and 0.002-0.05 deg; the CLI prints them;
    the fixes file is an input of the comparison's fingerprint."""
    from mvba.geometry import so3_log
    from mvba.model import SparseModel
    from tests._cli import run_cli

    model, c_true, R_true, out, truth = _enu_workspace_case(tmp_path, attitude=True)
    ws, seq = _enu_workspace_and_sequence(tmp_path, model, truth)
    (tmp_path / "cmp.yaml").write_text("mvba_batch: false\nreference: false\nplots: false\n"
                                       "ceres:\n  rig_prior: none\n")   # no sigma blocks
    rc, err = run_cli(["compare-batch", str(ws), "--sequence", str(seq), "--config",
                       str(tmp_path / "cmp.yaml")])
    assert rc == 0, err
    text = capsys.readouterr().out
    doc = json.loads((ws / "comparison.json").read_text())
    geo = doc["solutions"]["ceres_batch"]["georeference"]
    assert geo["position_priors"] == 37 and geo["attitude_priors"] == 40
    assert geo["fixes_rejected_frames"] == out.tolist() and geo["attitudes_rejected"] == 0
    assert doc["solutions"]["ceres_batch"]["datum_frame"] is None
    ab = doc["ground_truth"]["ceres_batch"]["absolute_enu"]["keyframes"]
    bm = SparseModel.load(ws / "batch_ceres")
    kf = model.keyframes
    e = np.linalg.norm(_centres(bm)[kf] - c_true[kf], axis=1)
    ang = np.degrees(np.linalg.norm(so3_log(bm.rig_from_world_R[kf] @ np.swapaxes(
        R_true[kf], 1, 2)), axis=1))
    assert abs(ab["position_rms_m"] - np.sqrt(np.mean(e ** 2))) < 1e-9
    assert abs(ab["rotation_rms_deg"] - np.sqrt(np.mean(ang ** 2))) < 1e-9
    assert 0.003 < ab["position_rms_m"] < 0.016 and 0.002 < ab["rotation_rms_deg"] < 0.05, ab
    inc = doc["ground_truth"]["incremental"]["absolute_enu"]["all_frame_sets"]
    assert inc["status"] == "ok" and inc["n"] == 40
    assert "ceres_batch georeferenced" in text and "absolute (keyframes, ENU" in text
    # the fixes are an input of the comparison: changed, the old one is not reused
    with open(tmp_path / "gnss.csv", "a") as f:
        f.write("# edited\n")
    rc, err = run_cli(["compare-batch", str(ws), "--sequence", str(seq), "--config",
                       str(tmp_path / "cmp.yaml")])
    assert rc != 0 and "gnss" in err, err
