"""Resolution-matched templates (`klt.blur_match`, mvba.tracking.klt).

The template is sampled once; the current patch is sampled through bilinear interpolation
(which blurs it) and at the warp's scale. Matching the two blurs removes most of the per-track
constant offset that a sharper template aligned to a blurrier patch shows (docs/tracking.md,
"Blur-matched templates").
"""
from __future__ import annotations

import cv2
import numpy as np

from mvba.tracking.klt import (INTERPOLATION_VARIANCE, make_templates, match_sigmas,
                               phase_variance, raw_patches, refine_affine, template_offsets,
                               templates_from_raw)
from test_tracking import _textured


def test_match_sigmas_equalise_the_two_blurs():
    """Over 5,000 random scales and template phases: both sigmas >= 0, one of them 0, and the
    template's blur (sigma_r^2 + v_T + sigma_t^2) equals the current patch's in template pixels
    ((sigma_r^2 + 1/6 + sigma_c^2) / s^2)."""
    rng = np.random.default_rng(0)
    s2 = np.exp(rng.uniform(np.log(0.3), np.log(3.0), 5000))
    vt = rng.uniform(0, 0.25, 5000)
    for blur in (0.0, 0.5, 0.7, 1.2):
        st, sc = match_sigmas(s2, vt, blur)
        assert np.all(st >= 0) and np.all(sc >= 0) and np.all(np.minimum(st, sc) == 0)
        np.testing.assert_allclose(blur ** 2 + vt + st ** 2,
                                   (blur ** 2 + INTERPOLATION_VARIANCE + sc ** 2) / s2, rtol=1e-12)


def test_phase_variance_is_the_variance_of_the_samplers_kernel():
    """The blur model's interpolation variance is the sampler's own: an impulse sampled with
    the alignments' bilinear sampler (`_sample_maps`, cv2.remap) at phase f spreads with the
    variance `phase_variance` gives (f (1 - f)), centred on the sample; over uniform phases
    its mean is INTERPOLATION_VARIANCE (1/6)."""
    from mvba.tracking.klt import _sample_maps

    img = np.zeros((3, 41), np.float32)
    img[1, 20] = 1.0
    k = np.arange(41, dtype=np.float64)
    phases = np.arange(64) / 64
    var = []
    for f in phases:
        w = _sample_maps(img, (k + f).astype(np.float32)[None],
                         np.ones((1, 41), np.float32))[0].astype(np.float64)
        off = k + f - 20
        assert abs(w.sum() - 1) < 1e-6 and abs((w * off).sum()) < 1e-6
        var.append((w * off ** 2).sum())
    np.testing.assert_allclose(var, phase_variance(np.c_[phases, np.zeros(64)]) * 2,
                               atol=1e-6)        # phase_variance: the mean of x and y (y = 0)
    assert abs(np.mean(var) - INTERPOLATION_VARIANCE) < 2e-3


def test_phase_variance():
    pts = np.array([[10.0, 20.0], [10.5, 20.5], [3.25, 7.0]])
    np.testing.assert_allclose(phase_variance(pts), [0.0, 0.25, 0.5 * 0.25 * 0.75])


def test_unblurred_raw_template_equals_the_sampled_one():
    """sigma 0: the template built from the raw patch has `make_templates`' values at whole and
    sub-pixel positions, and its gradient and Gauss-Newton operator at whole pixels (between
    pixels the raw patch's central difference spans 2 px, `make_templates`' 1 px)."""
    img = _textured(1, 120, 160)
    pts = np.array([[60.0, 50.0], [90.3, 70.7], [110.0, 40.0]], np.float32)
    offs = template_offsets(11)
    tm, gr, G, _ = make_templates(img, pts, offs)
    tb, gb, Gb = templates_from_raw(raw_patches(img, pts, 11), np.zeros(3), offs)
    np.testing.assert_allclose(tb, tm, atol=2e-5)
    whole = [0, 2]
    np.testing.assert_allclose(gb[whole], gr[whole], atol=2e-5)
    np.testing.assert_allclose(Gb[whole], G[whole], rtol=2e-3, atol=2e-6)


class _Waves:
    """A sum of plane waves (wavelengths 3-30 px at scale 1) imaged through a Gaussian PSF of
    `psf` px: exactly, at any zoom s about `c0` and shift d (each wave's amplitude times
    exp(-(psf / s)^2 |k|^2 / 2)), the image formation the blur matching assumes."""

    def __init__(self, seed=0, n=60, shape=(240, 320), psf=0.7):
        rng = np.random.default_rng(seed)
        k = rng.normal(size=(n, 2))
        self.k = k / np.linalg.norm(k, axis=1, keepdims=True) * \
            (2 * np.pi / rng.uniform(3, 30, n))[:, None]
        self.phase = rng.uniform(0, 2 * np.pi, n)
        self.amp = rng.uniform(5, 12, n)
        self.shape, self.psf = shape, psf
        self.c0 = np.array(shape[::-1]) / 2

    def image(self, scale=1.0, d=(0.0, 0.0)):
        H, W = self.shape
        y, x = np.mgrid[0:H, 0:W].astype(np.float64)
        X = (np.stack([x, y], -1) - self.c0 - d) / scale + self.c0
        a = self.amp * np.exp(-0.5 * (self.psf / scale) ** 2 * (self.k ** 2).sum(1))
        return (128 + np.sin(X @ self.k.T + self.phase) @ a).astype(np.float32)


def _offsets(waves, pts, offs, scale, blur_matched, seed):
    """Per-track mean error (px) over 12 frames of the scene zoomed by `scale` and shifted by
    random sub-pixel amounts, sensor noise 1 grey level, against a template of scale 1."""
    rng = np.random.default_rng(seed)
    first = waves.image() + rng.normal(0, 1, waves.shape).astype(np.float32)
    if blur_matched:
        sig_t, sig_c = match_sigmas(np.full(len(pts), scale ** 2), phase_variance(pts),
                                    waves.psf)
        tm, _, G = templates_from_raw(raw_patches(first, pts.astype(np.float32), 11), sig_t, offs)
    else:
        tm, _, G, _ = make_templates(first, pts, offs)
        sig_c = np.zeros(len(pts))
    err = []
    for _ in range(12):
        d = rng.uniform(-3, 3, 2)
        img = waves.image(scale, d) + rng.normal(0, 1, waves.shape).astype(np.float32)
        if sig_c.max() > 0:          # one zoom here: one blur of the current image
            img = cv2.GaussianBlur(img, (0, 0), float(sig_c.mean()))
        true = scale * (pts - waves.c0) + waves.c0 + d
        A = np.broadcast_to(scale * np.eye(2), (len(pts), 2, 2))
        c, _, _ = refine_affine(img, true, A, tm, G, offs, 6)
        err.append(c - true)
    return np.linalg.norm(np.mean(err, axis=0), axis=1)


def test_blur_matched_templates_cut_the_per_track_offset():
    """A template taken on whole pixels aligned to sub-pixel-shifted frames at zoom 1, 0.7 (a
    receding feature: the template is blurred) and 1.4 (an approaching one: the current image
    is): the blur-matched template's per-track offsets are smaller (median and 90th
    percentile)."""
    waves = _Waves(seed=2)
    scene = waves.image()
    pts = cv2.goodFeaturesToTrack(np.clip(scene, 0, 255).astype(np.uint8), 80, 0.01, 8,
                                  blockSize=5).reshape(-1, 2).astype(np.float64)
    pts = pts[np.all((pts > 60) & (pts < np.array([260, 180])), axis=1)]
    assert len(pts) >= 20
    offs = template_offsets(11)
    for scale in (1.0, 0.7, 1.4):
        plain = _offsets(waves, pts, offs, scale, False, seed=3)
        matched = _offsets(waves, pts, offs, scale, True, seed=3)
        assert np.median(matched) < 0.8 * np.median(plain), (scale, np.median(matched),
                                                             np.median(plain))
        assert np.percentile(matched, 90) < np.percentile(plain, 90), scale


def test_refine_affine_levels_is_refine_affine_per_level_to_the_bit():
    """One alignment over all blur levels (`refine_affine_levels`) gives the positions, warps,
    NCC and residuals of one `refine_affine` call per level, bit for bit: with a
    single-feature level (numpy's gemv row), a start 2.5 px off, a grown warp and a feature at
    the image's edge, through levels kept in reused buffers (`blurred_levels`)."""
    from mvba.tracking.klt import IMAGE_SIGMA_STEP, blurred_levels, refine_affine_levels

    rng = np.random.default_rng(5)
    img = cv2.GaussianBlur(_textured(2, 240, 320), (0, 0), 0.8)
    offs = template_offsets(11)
    n = 40
    pts = np.column_stack([rng.uniform(8, 312, n), rng.uniform(8, 232, n)]).astype(np.float32)
    pts[0] = (2.0, 120.0)                                            # at the left edge
    tm, _, G, _ = make_templates(img, pts, offs)
    start = (pts + rng.normal(0, 0.8, (n, 2))).astype(np.float32)
    start[1] += 2.5                                                  # leaves its tiles
    A = np.broadcast_to(np.eye(2, dtype=np.float32), (n, 2, 2)).copy()
    A[2] *= 1.5                                                      # a grown warp
    level = rng.choice([0, 1, 2, 3, 4], n)
    level[3] = 6                                                     # alone at its level
    whole = [img] + [cv2.GaussianBlur(img, (0, 0), L * IMAGE_SIGMA_STEP) for L in range(1, 7)]
    buffers = [np.full_like(img, np.nan) for _ in range(3)]         # grown to 6 levels
    kept, kept_level = blurred_levels(img, level * IMAGE_SIGMA_STEP, buffers)
    assert np.array_equal(kept_level, level) and kept[3] is buffers[2] and len(buffers) == 6
    for iterations in (2, 6):
        want = [np.zeros((n, 2)), np.zeros((n, 2, 2)), np.zeros(n), np.zeros((n, len(offs)))]
        for L in np.unique(level):
            i = np.flatnonzero(level == L)
            for w, v in zip(want, refine_affine(whole[L], start[i], A[i], tm[i], G[i], offs,
                                                iterations, return_residual=True)):
                w[i] = v
        for images in (whole, kept):
            got = refine_affine_levels(images, level, start, A, tm, G, offs, iterations)
            for w, g in zip(want, got):
                assert np.array_equal(w, g, equal_nan=True)
