"""The cameras' image blur measured on board edges (`mvba.calibration.blur`) and its use by the
tracker (`klt.image_blur_px: rig`).

Ground truth: a chessboard seen by a fisheye at an angle, imaged through an exact Gaussian PSF
of sigma and integrated over square pixels (rendered 8 x 8 times finer, blurred there, then
box-averaged), so the true blur as the tracker means it (the pixel values' own blur at their
centres) is sqrt(sigma^2 + 1/12) px.
"""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from mvba.calibration.blur import board_edges, edge_band, fit_edge_spread, measure_blur
from mvba.calibration.target import target_from_dict
from mvba.cameras import camera_from_colmap
from mvba.config import load_config
from mvba.errors import ConfigError
from mvba.rig import Rig
from mvba.tracking.config import TrackConfig, resolve_image_blur

CAM = camera_from_colmap("OPENCV_FISHEYE", 752, 480,
                         [250, 250, 375.5, 239.5, 0.01, -0.005, 0.001, 0.0])
NX, NY, SQUARE = 11, 7, 0.04


def _render_board(sigma_px: float, tilt: float, offset, noise: float, seed: int, S: int = 8):
    """(8-bit image, inner-corner pixels (NY, NX, 2)) of a chessboard 0.6 m in front of CAM
    (only the board's bounding box is rendered; grey 128 elsewhere)."""
    rng = np.random.default_rng(seed)
    c, s = np.cos(tilt), np.sin(tilt)
    R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    n, o = R[:, 2], np.array([offset[0], offset[1], 0.6])
    ii, jj = np.meshgrid(np.arange(-6, 7), np.arange(-4, 5))
    outline = np.stack([ii.ravel(), jj.ravel(), 0 * ii.ravel()], 1) * SQUARE
    box, ok = CAM.project(outline @ R.T + o)
    assert ok.all()
    (x0, y0), (x1, y1) = np.floor(box.min(0)).astype(int) - 4, np.ceil(box.max(0)).astype(int) + 4
    ys, xs = np.mgrid[y0 * S:(y1 + 1) * S, x0 * S:(x1 + 1) * S]
    px = np.stack([(xs + 0.5) / S - 0.5, (ys + 0.5) / S - 0.5], -1).reshape(-1, 2)
    rays = CAM.unproject(px)
    t = (o @ n) / (rays @ n)
    X = rays * t[:, None] - o
    bx, by = X @ R[:, 0], X @ R[:, 1]
    v = np.where((np.floor(bx / SQUARE) + np.floor(by / SQUARE)) % 2 == 0, 30.0, 220.0)
    v[(t < 0) | (np.abs(bx) > 6 * SQUARE) | (np.abs(by) > 4 * SQUARE)] = 128.0
    fine = v.reshape(ys.shape)
    if sigma_px > 0:
        fine = cv2.GaussianBlur(fine, (0, 0), sigma_px * S)
    h, w = ys.shape[0] // S, ys.shape[1] // S
    img = np.full((CAM.height, CAM.width), 128.0)
    img[y0:y1 + 1, x0:x1 + 1] = fine.reshape(h, S, w, S).mean((1, 3))
    img += rng.normal(0, noise, img.shape)
    ii, jj = np.meshgrid(np.arange(-5, 6), np.arange(-3, 4))
    corners = np.stack([ii.ravel(), jj.ravel(), 0 * ii.ravel()], 1) * SQUARE
    pix, ok = CAM.project(corners @ R.T + o)
    assert ok.all()
    return np.clip(img, 0, 255).round().astype(np.uint8), pix.reshape(NY, NX, 2)


@pytest.mark.parametrize("sigma_px", [0.3, 0.5, 0.7, 1.0, 1.4])
def test_measured_blur_is_the_psf_and_pixel_area(sigma_px):
    """Two views (tilted 0.3 / -0.5 rad, off-centre) of one board through `measure_blur`: the
    median over 80 edges (40 per image) within 0.01 px of sqrt(sigma^2 + 1/12), the quartiles within
    0.03 px (noise 1 grey level)."""
    target = target_from_dict({"type": "chessboard", "inner_corners": [NX, NY],
                               "square_size": SQUARE})
    images, cam, frame, cid, pixel = [], [], [], [], []
    for f, (tilt, off) in enumerate([(0.3, (0.05, -0.03)), (-0.5, (-0.08, 0.04))]):
        img, pix = _render_board(sigma_px, tilt, off, noise=1.0, seed=f)
        images.append(img)
        cam += [0] * NX * NY
        frame += [f] * NX * NY
        cid += list(range(NX * NY))
        pixel.append(pix.reshape(-1, 2))
    det = SimpleNamespace(camera_names=["cam0"], camera=np.array(cam), frame=np.array(frame),
                          corner_id=np.array(cid), pixel=np.concatenate(pixel))
    (res,) = measure_blur(lambda c, f: images[f], det, [CAM], target)
    truth = np.sqrt(sigma_px ** 2 + 1 / 12)
    assert res.edges >= 70
    assert abs(res.sigma_px - truth) < 0.01, (res.sigma_px, truth)
    assert truth - 0.03 < res.sigma_p25_px <= res.sigma_px <= res.sigma_p75_px < truth + 0.03


def test_edge_spread_fit_recovers_its_parameters():
    """The batched fit on exact edge spread functions (2,000 random edges of sigma 0.3-1.6 px,
    bright side at d > 0 (as `edge_band` orients them),
    70 pixels at random distances within 5 px plus padding, noise 0.5 grey levels): no bias
    (mean relative error within 0.2 %), median error < 0.6 %, 99th percentile < 3 % (the
    sharpest edges have the fewest pixels on their slope)."""
    rng = np.random.default_rng(3)
    S, P = 2000, 80
    sigma = rng.uniform(0.3, 1.6, S)
    a, b, d0 = rng.uniform(10, 80, S), rng.uniform(60, 180, S), rng.uniform(-0.7, 0.7, S)
    d = rng.uniform(-5, 5, (S, P))
    from scipy.special import erf
    v = a[:, None] + b[:, None] * 0.5 * (1 + erf((d - d0[:, None]) / (sigma[:, None]
                                                                     * np.sqrt(2))))
    v += rng.normal(0, 0.5, v.shape)
    w = np.ones_like(d)
    w[:, 70:] = 0                                     # padding of shorter edges
    est, contrast, rms = fit_edge_spread(d, v, w)
    rel = est / sigma - 1
    assert abs(rel.mean()) < 0.002 and np.median(np.abs(rel)) < 0.006
    assert np.percentile(np.abs(rel), 99) < 0.03
    assert np.percentile(np.abs(contrast / b - 1), 99) < 0.01
    assert np.all(rms < 0.7)


def test_edge_band_distances_follow_the_curved_edge():
    """Near a fisheye's image border a straight board edge is curved; the band's distances are
    measured to its projected arc: an edge 130 px long at 68-72 deg, every band pixel's |d|
    against its exact distance to the arc (densely projected) within 0.01 px, while the
    chord's straight line is off by more than 0.1 px."""
    ra = np.array([np.sin(np.radians(68)), 0.15, np.cos(np.radians(68))])
    rb = np.array([np.sin(np.radians(72)), -0.35, np.cos(np.radians(72))])
    ra, rb = ra / np.linalg.norm(ra), rb / np.linalg.norm(rb)
    pa, pb = CAM.project(np.stack([ra, rb]))[0]
    assert np.linalg.norm(pb - pa) > 100
    ys, xs = np.mgrid[0:CAM.height, 0:CAM.width]
    d, vx = edge_band((xs % 256).astype(np.uint8), CAM, pa, pb, 4.0)
    _, vy = edge_band((ys % 256).astype(np.uint8), CAM, pa, pb, 4.0)
    mid = 0.5 * (pa + pb)                              # undo the mod 256 near the edge
    q = np.stack([vx + 256 * np.round((mid[0] - vx) / 256),
                  vy + 256 * np.round((mid[1] - vy) / 256)], 1)
    assert len(d) > 150
    ang = np.arccos(ra @ rb)
    u = np.linspace(0, 1, 40001)[:, None]
    arc = CAM.project((np.sin((1 - u) * ang) * ra + np.sin(u * ang) * rb) / np.sin(ang))[0]
    exact = np.min(np.linalg.norm(q[:, None, :] - arc[None, :, :], axis=2), axis=1)
    assert np.max(np.abs(np.abs(d) - exact)) < 0.01
    c = (pb - pa) / np.linalg.norm(pb - pa)
    chord = np.abs((q - pa) @ np.array([-c[1], c[0]]))
    assert np.max(np.abs(chord - exact)) > 0.1


def test_board_edges_of_each_target_type():
    """Edges between neighbouring corners, with the clear band on either side (fractions of
    the edge): a chessboard's squares; a ChArUco white square's margin (10 mm of 80) before
    its marker's black border (60 mm / 6 bits); an AprilGrid tag's own four sides only."""
    cb = target_from_dict({"type": "chessboard", "inner_corners": [9, 6], "square_size": 0.1})
    pairs, geom = board_edges(cb)
    assert len(pairs) == 8 * 6 + 9 * 5
    assert np.all(geom[:, :2] == 0.45) and np.all(np.isinf(geom[:, 2]))
    ch = target_from_dict({"type": "charuco", "squares": [10, 7], "square_size": 0.08,
                           "marker_size": 0.06, "dictionary": "DICT_4X4_250"})
    pairs, geom = board_edges(ch)
    assert len(pairs) == 8 * 6 + 9 * 5
    assert np.allclose(geom, [0.45, 0.125, 0.125, 0.125])
    ag = target_from_dict({"target_type": "aprilgrid", "tagCols": 6, "tagRows": 6,
                           "tagSize": 0.088, "tagSpacing": 0.3})
    pairs, geom = board_edges(ag)
    assert len(pairs) == 36 * 4 and np.all(pairs[:, 0] // 4 == pairs[:, 1] // 4)
    assert np.allclose(geom, [0.2, 0.3, 0.3, 0.2])


def test_strip_edges_fit_the_margin_and_the_marker_border():
    """A ChArUco edge's bright side is a white margin m px wide, then the marker's black
    border: on 1,000 random rows (m 2-6 px, sigma 0.3 px to m / 2, the range `measure_blur`
    accepts; 90 pixels from -5 px to m + 3 px, noise 0.5 grey levels, m given 10 % off) the
    two-edge model recovers sigma without bias (mean within 0.5 %, median error < 1 %, 95 %
    within 5 %); a one-edge fit of the same rows' margin alone is biased low."""
    from scipy.special import erf

    rng = np.random.default_rng(5)
    S, P = 1000, 90
    m = rng.uniform(2.0, 6.0, S)
    sigma = rng.uniform(0.3, 0.5 * m)
    d0 = rng.uniform(-0.5, 0.5, S)
    d = -5.0 + rng.random((S, P)) * (m[:, None] + 8.0)

    def Phi(z):
        return 0.5 * (1 + erf(z / np.sqrt(2)))

    v = 30 + 190 * (Phi((d - d0[:, None]) / sigma[:, None])
                    - Phi((d - d0[:, None] - m[:, None]) / sigma[:, None]))
    v += rng.normal(0, 0.5, v.shape)
    est, _, _ = fit_edge_spread(d, v, np.ones_like(d), m * rng.uniform(0.9, 1.1, S))
    rel = est / sigma - 1
    assert np.isfinite(est).all()
    assert abs(rel.mean()) < 0.005 and np.median(np.abs(rel)) < 0.01
    assert np.percentile(np.abs(rel), 95) < 0.05
    inside = d < m[:, None] - 1.0                 # a one-edge fit, given only the margin
    one, _, _ = fit_edge_spread(np.where(inside, d, 0.0), v, inside.astype(float))
    assert np.nanmedian(one / sigma - 1) < -0.05


def test_rig_round_trip_and_rig_value_for_the_tracker(tmp_path: Path):
    rig = Rig.load(Path(__file__).parents[1] / "sample_data" / "uav" / "rig.yaml")
    assert all(c.image_blur_px is None for c in rig.cameras)
    cfg = TrackConfig()
    assert resolve_image_blur(cfg, rig) is cfg                   # a number: unchanged
    rig_cfg = load_config(TrackConfig, {"klt": {"image_blur_px": "rig"}})
    with pytest.raises(ConfigError, match="not measured for cam0, cam1, cam2, cam3"):
        resolve_image_blur(rig_cfg, rig)
    for i, v in enumerate([0.61, 0.98, 0.72, 0.70]):
        rig = rig.replace_camera(i, image_blur_px=v)
    rig.save(tmp_path / "rig.yaml")
    back = Rig.load(tmp_path / "rig.yaml")
    assert [c.image_blur_px for c in back.cameras] == [0.61, 0.98, 0.72, 0.70]
    assert resolve_image_blur(rig_cfg, back).klt.image_blur_px == pytest.approx(0.71)
    from mvba.tracking.tracker import RigTracker
    R, t = back.cam_from_rig_arrays()
    with pytest.raises(ConfigError, match="resolved from the rig"):
        RigTracker([c.camera for c in back.cameras], R, t, back.stereo_pairs, rig_cfg)
