"""The tracker's fast replacements of general numpy routines give the same numbers."""
from __future__ import annotations

import numpy as np

from mvba.tracking.twoview import percentile_linear


def test_percentile_linear_equals_numpy_to_the_bit():
    rng = np.random.default_rng(3)
    for _ in range(3000):
        n = int(rng.integers(1, 400))
        x = rng.standard_exponential(n) * rng.uniform(0.01, 100)
        if rng.random() < 0.3:
            x = np.round(x, 1)                       # ties
        for q in (0, 10, 50, 80, 95, 100):
            assert percentile_linear(x, q) == float(np.percentile(x, q))
    x = np.array([1.0, np.nan, 3.0])
    assert np.isnan(percentile_linear(x, 80)) and np.isnan(np.percentile(x, 80))


def test_essential_8pt_minimal_samples_qr_equals_svd():
    """The minimal-sample null vector (QR of A^T) gives the SVD's essential matrices."""
    from mvba.tracking.twoview import essential_8pt, sampson_sphere

    rng = np.random.default_rng(5)
    X = rng.normal(size=(64, 3)) + [0.0, 0.0, 6.0]
    a = 0.1
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    t = np.array([0.3, -0.1, 0.05])
    f1 = X / np.linalg.norm(X, axis=1, keepdims=True)
    x2 = X @ R.T + t
    f2 = x2 / np.linalg.norm(x2, axis=1, keepdims=True)
    f2n = f2 + 1e-3 * rng.normal(size=f2.shape)
    f2n /= np.linalg.norm(f2n, axis=1, keepdims=True)
    idx = rng.integers(0, 64, size=(200, 8))
    E = essential_8pt(f1[idx], f2n[idx])
    A = (f2n[idx][..., :, :, None] * f1[idx][..., :, None, :]).reshape(200, 8, 9)
    e = np.linalg.svd(A, full_matrices=True)[2][..., -1, :].reshape(200, 3, 3)
    U, _, Vt = np.linalg.svd(e)
    E_svd = (U * np.array([1.0, 1.0, 0.0])) @ Vt
    distinct = np.array([len(set(i)) == 8 for i in idx])
    sign = np.sign((E * E_svd).sum(axis=(1, 2)))[:, None, None]
    assert np.abs(E - sign * E_svd)[distinct].max() < 1e-8
    # exact correspondences: the true E explains every ray pair
    E0 = essential_8pt(f1[None, :8], f2[None, :8])[0]
    assert sampson_sphere(E0, f1, f2).max() < 1e-9


def _two_views(rng, n=200, noise_px=0.3, sigma=1 / 300):
    X = rng.normal(size=(n, 3)) * [4.0, 4.0, 2.0] + [0.0, 0.0, 8.0]
    a = 0.03
    R = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    t = np.array([0.4, 0.05, 0.1])
    f1 = X / np.linalg.norm(X, axis=1, keepdims=True)
    x2 = X @ R.T + t
    f2 = x2 / np.linalg.norm(x2, axis=1, keepdims=True)
    f2 = f2 + rng.normal(size=f2.shape) * noise_px * sigma / np.sqrt(2)
    f2 /= np.linalg.norm(f2, axis=1, keepdims=True)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return f1, f2, tx @ R, sigma


def test_two_view_without_outliers_keeps_all_without_msac(monkeypatch):
    from mvba.tracking import twoview
    from mvba.tracking.config import OutlierConfig

    cfg = OutlierConfig()
    for seed in range(5):
        f1, f2, E_true, sigma = _two_views(np.random.default_rng(seed))
        scale = np.full(len(f1), sigma)
        res = twoview.check_two_view(f1, f2, scale, cfg, np.random.default_rng(0))
        assert res.model == "E" and res.inliers.all() and res.hypotheses == 1   # no MSAC
        # its E is the true one to the noise: residuals of the true correspondences < 1 px
        assert (twoview.sampson_sphere(res.E, f1, f2) / sigma).max() < 0.5 * cfg.threshold_px
        # and the MSAC, forced, keeps every track too
        monkeypatch.setattr(twoview, "ALL_INLIER_FRACTION", 0.0)
        full = twoview.check_two_view(f1, f2, scale, cfg, np.random.default_rng(0))
        monkeypatch.undo()
        assert full.model == "E" and full.inliers.all() and full.hypotheses > 1


def test_two_view_with_one_outlier_runs_the_msac_and_ends_it():
    from mvba.tracking import twoview
    from mvba.tracking.config import OutlierConfig

    cfg = OutlierConfig()
    rng = np.random.default_rng(11)
    f1, f2, E_true, sigma = _two_views(rng)
    # one track ~2 thresholds off its epipolar curve: moved across it in the image
    g = E_true @ f1[7]
    across = g - (g @ f2[7]) * f2[7]
    f2[7] += 4.0 * sigma * across / np.linalg.norm(across)
    f2[7] /= np.linalg.norm(f2[7])
    assert twoview.sampson_sphere(E_true, f1[7:8], f2[7:8])[0] / sigma > 2.5
    res = twoview.check_two_view(f1, f2, np.full(len(f1), sigma), cfg, np.random.default_rng(0))
    assert res.model == "E" and res.hypotheses > 1                  # the MSAC ran
    assert not res.inliers[7] and res.inliers.sum() >= len(f1) - 2


def test_border_mask_is_rebuilt_whenever_it_would_change():
    """`_update_mask` skips the rebuild unless a pixel newly passes `border_level`: the mask
    must always equal the one rebuilt from the brightest images seen so far."""
    from mvba.cameras import camera_from_colmap
    from mvba.tracking.config import TrackConfig
    from mvba.tracking.tracker import RigTracker

    W, H = 320, 240
    cam = camera_from_colmap("OPENCV_FISHEYE", W, H, [110.0, 110.0, 160.0, 120.0, 0, 0, 0, 0],
                             np.radians(95))
    tr = RigTracker([cam], np.eye(3)[None], np.zeros((1, 3)), [], TrackConfig())
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:H, :W]
    r = np.hypot(xx - W / 2, yy - H / 2)
    changes = 0
    for k in range(30):
        lit_radius = 60 + 3 * k if k < 20 else 120       # the lit disc grows, then stays
        img = np.where(r < lit_radius, rng.integers(40, 200, (H, W)), rng.integers(0, 8, (H, W)))
        before = tr.masks[0]
        tr._update_mask(0, img.astype(np.uint8))
        changes += tr.masks[0] is not before
        got = tr.masks[0].copy()
        tr._mask_from_seen(0)
        assert np.array_equal(got, tr.masks[0]), k
    assert changes >= 10                                  # the skip was really exercised
