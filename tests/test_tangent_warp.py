"""The template warp in the ray's tangent plane (mvba.tracking.klt, `klt.template_warp`).

Geometry first (frames, the local cubic maps, rotations, the stretch measure) over thousands of
random samples, then the alignment itself on an exactly rendered textured plane seen by a
fisheye from two poses: the homography recovers the true projection where the pixel-affine
warp is biased by the second-order terms it leaves out.
"""
from __future__ import annotations

import numpy as np
import pytest

from mvba.cameras.opencv_fisheye import OpenCVFisheye
from mvba.tracking.klt import (_apply_maps, _rotation_between, local_maps,
                               make_tangent_templates, make_templates, refine_affine,
                               refine_homography, tangent_frames, template_offsets,
                               warp_scales)


def fisheye(width=752, height=480, f=152.0):
    return OpenCVFisheye(width, height, [f, f, width / 2 + 0.3, height / 2 - 1.1, -0.015, 0.002,
                                         -0.0006, 5e-05], max_ray_angle=np.radians(95))


def valid_pixels(cam, n, seed=0, margin=12):
    rng = np.random.default_rng(seed)
    pix = rng.uniform([margin, margin], [cam.width - margin, cam.height - margin], (4 * n, 2))
    _, ok = cam.unproject_with_validity(pix)
    return pix[ok][:n]


def test_tangent_frames_are_orthogonal_and_pixel_scaled():
    cam = fisheye()
    pix = valid_pixels(cam, 3000)
    F = tangent_frames(cam, pix)
    s = np.linalg.norm(F[:, :, 0], axis=1)
    G = np.swapaxes(F, 1, 2) @ F
    np.testing.assert_allclose(G, np.einsum("n,ij->nij", np.ones(len(F)), np.eye(3))
                               * np.r_[1, 1, 0][None, :, None] * s[:, None, None] ** 2
                               + np.eye(3)[2] * np.eye(3)[2][:, None], atol=1e-12)
    # the centre ray is the pixel's ray; one tangent unit along e1 is ~ one pixel along x
    np.testing.assert_allclose(cam.project(F[:, :, 2])[0], pix, atol=1e-9)
    step, _ = cam.project(F[:, :, 2] + F[:, :, 0])
    np.testing.assert_allclose(step[:, 0] - pix[:, 0], 1.0, atol=0.02)
    np.testing.assert_allclose(step[:, 1] - pix[:, 1], 0.0, atol=0.02)


def test_local_cubic_maps_match_the_projection_over_a_patch():
    """The cubic of tangent coordinates -> pixels is within 1e-3 px of the camera's projection
    over +-6 px around 3,000 random pixels, up to 95 deg from the axis."""
    cam = fisheye()
    pix = valid_pixels(cam, 3000, seed=1)
    F = tangent_frames(cam, pix)
    Q = local_maps(cam, F)
    g = np.stack(np.meshgrid(np.arange(-6.0, 7), np.arange(-6.0, 7)), -1).reshape(-1, 2)
    h = np.broadcast_to(g, (len(pix),) + g.shape)
    rays = F[:, None, :, 2] + h[..., :1] * F[:, None, :, 0] + h[..., 1:] * F[:, None, :, 1]
    exact, _ = cam.project(rays.reshape(-1, 3))
    err = np.linalg.norm(_apply_maps(Q, h) - exact.reshape(h.shape), axis=-1)
    assert err.max() < 1e-3, err.max()


def test_rotation_between_takes_a_to_b():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(4000, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = a + rng.normal(scale=0.3, size=a.shape)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    R = _rotation_between(a, b)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, a), b, atol=1e-12)
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_template_tangent_coordinates_round_trip():
    """The birth warp maps each template pixel's tangent coordinates back to that pixel."""
    cam = fisheye()
    pix = valid_pixels(cam, 500, seed=3)
    offs = template_offsets(11)
    image = np.random.default_rng(4).uniform(0, 255, (cam.height, cam.width)).astype(np.float32)
    _, _, G, tg, F, _ = make_tangent_templates(image, cam, pix.astype(np.float32), offs)
    assert G.shape == (len(pix), 8, len(offs))
    rays = np.einsum("nij,nkj->nki", F, np.concatenate([tg, np.ones(tg.shape[:2] + (1,))], -1))
    back, _ = cam.project(rays.reshape(-1, 3))
    want = pix.astype(np.float32)[:, None, :].astype(np.float64) + offs[None]
    np.testing.assert_allclose(back.reshape(want.shape), want, atol=2e-4)   # float32 tg


def test_warp_scales_measure_the_patch_stretch_not_the_lens():
    cam = fisheye()
    pix = valid_pixels(cam, 2000, seed=5)
    F = tangent_frames(cam, pix)
    hi, lo = warp_scales(cam, F)
    np.testing.assert_allclose(hi, 1.0, atol=1e-9)
    np.testing.assert_allclose(lo, 1.0, atol=1e-9)
    hi, lo = warp_scales(cam, F @ np.diag([1.7, 0.6, 1.0]))
    np.testing.assert_allclose(hi, 1.7, atol=1e-9)
    np.testing.assert_allclose(lo, 0.6, atol=1e-9)


# ------------------------------------------------------------------------- the alignment
def _plane_texture(seed=1, waves=60):
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(waves, 2))
    k /= np.linalg.norm(k, axis=1, keepdims=True)
    k *= (2 * np.pi / rng.uniform(0.12, 1.5, waves))[:, None]
    ph, amp = rng.uniform(0, 2 * np.pi, waves), rng.uniform(0.5, 1, waves)

    def tex(X, Y):
        s = np.sum(amp * np.sin(X[..., None] * k[:, 0] + Y[..., None] * k[:, 1] + ph), -1)
        return 128 + 60 * np.tanh(s / 3)
    return tex


def _pose(x, pitch_deg=40.0, height=8.0):
    """world_from_camera (R, centre): camera looking along +x, pitched down; world z up."""
    p = np.radians(pitch_deg)
    fwd = np.array([np.cos(p), 0, -np.sin(p)])
    right = np.array([0, -1.0, 0])
    return np.stack([right, np.cross(fwd, right), fwd], 1), np.array([x, 0, height])


def _render(cam, tex, R, C, ss=3):
    """The ground plane z = 0 through the camera, each pixel the mean of ss x ss sub-rays."""
    H, W = cam.height, cam.width
    vg, ug = np.mgrid[0:H, 0:W].astype(float)
    img = np.zeros(H * W)
    for dy in (np.arange(ss) + 0.5) / ss - 0.5:
        for dx in (np.arange(ss) + 0.5) / ss - 0.5:
            rays, v = cam.unproject_with_validity(np.stack([ug + dx, vg + dy], -1).reshape(-1, 2))
            d = rays @ R.T
            ok = v & (d[:, 2] < -1e-3)
            P = C + (-C[2] / np.where(ok, d[:, 2], -1.0))[:, None] * d
            img += np.where(ok, tex(P[:, 0], P[:, 1]), 0)
    return (img / ss ** 2).reshape(H, W).astype(np.float32)


def test_tangent_affine_operator_solves_the_six_affine_parameters_only():
    """`klt.template_warp: tangent_affine`: the Gauss-Newton operator's projective rows are 0 and
    its affine rows are the least-squares inverse of the six affine steepest-descent images (a
    refinement then never changes the warp's projective part)."""
    from mvba.tracking.klt import _tangent_operator

    cam = fisheye()
    rng = np.random.default_rng(3)
    pix = valid_pixels(cam, 50, seed=4)
    offs = template_offsets(11)
    img = rng.normal(128, 30, (cam.height, cam.width)).astype(np.float32)
    _, grad, G8, tg, F, J = make_tangent_templates(img, cam, pix, offs)
    _, _, G6, tg6, F6, _ = make_tangent_templates(img, cam, pix, offs, projective=False)
    assert G6.shape == G8.shape
    np.testing.assert_array_equal(G6[:, 6:], 0.0)
    np.testing.assert_array_equal(tg6, tg)
    gg = np.einsum("nkdi,nkd->nki", J.astype(np.float64), grad.astype(np.float64))
    x, y = tg[..., 0].astype(np.float64), tg[..., 1].astype(np.float64)
    SD6 = np.stack([gg[..., 0] * x, gg[..., 1] * x, gg[..., 0] * y, gg[..., 1] * y,
                    gg[..., 0], gg[..., 1]], -1)
    np.testing.assert_allclose(G6[:, :6].astype(np.float64) @ SD6,      # (damping 1e-3)
                               np.broadcast_to(np.eye(6), (len(pix), 6, 6)), atol=5e-3)
    G = _tangent_operator(grad, tg, J, None, 1e-3, projective=False)
    np.testing.assert_allclose(G, G6, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_homography_removes_the_affine_warps_bias_on_a_plane():
    """A textured ground plane (pixel-integrated rendering), a fisheye 8 m above it moving 3 m
    forward: features' mean error along the image radius against the exact projection. The
    affine warp's is -0.024 px (the second-order terms it leaves out, measured), the tangent
    homography's within 0.008 px of 0 and at most a third of the affine's; neither is noisier."""
    import cv2

    cam = fisheye()
    tex = _plane_texture()
    R1, C1 = _pose(0.0)
    R2, C2 = _pose(3.0)
    I1, I2 = _render(cam, tex, R1, C1), _render(cam, tex, R2, C2)
    pts = cv2.goodFeaturesToTrack(I1.astype(np.uint8), 400, 0.01, 10, blockSize=5)
    pts = pts.reshape(-1, 2).astype(np.float32)
    d = cam.unproject(pts.astype(float)) @ R1.T
    P = C1 + (-C1[2] / d[:, 2])[:, None] * d
    q, v = cam.project((P - C2) @ R2)
    ok = v & np.all((q > 20) & (q < [cam.width - 20, cam.height - 20]), axis=1) & (pts[:, 1] > 20)
    p1, q2 = pts[ok], q[ok]
    assert len(p1) > 80
    start = (q2 + np.random.default_rng(0).normal(0, 0.3, q2.shape)).astype(np.float32)
    offs = template_offsets(11)
    T, _, G, _ = make_templates(I1, p1, offs)
    ca, _, _ = refine_affine(I2, start, np.broadcast_to(np.eye(2), (len(p1), 2, 2)), T, G, offs,
                             20)
    Tt, _, G8, tg, F, _ = make_tangent_templates(I1, cam, p1, offs)
    ch, _, _ = refine_homography(I2, cam, start, F, Tt, G8, tg, 20)
    _, _, G6, _, _, _ = make_tangent_templates(I1, cam, p1, offs, projective=False)
    ct, _, _ = refine_homography(I2, cam, start, F, Tt, G6, tg, 20)
    u = q2 - cam.params[2:4]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    errs = {}
    for name, c in (("affine", ca), ("homography", ch), ("tangent_affine", ct)):
        e = c - q2
        good = np.linalg.norm(e, axis=1) < 1
        assert good.mean() > 0.95
        errs[name] = (float(np.mean(np.sum(e[good] * u[good], 1))),
                      float(np.sqrt(np.mean(np.sum(e[good] ** 2, 1)))))
    rad_a, rms_a = errs["affine"]
    rad_h, rms_h = errs["homography"]
    assert rad_a < -0.01, errs           # the affine warp's bias is there (inwards)
    assert abs(rad_h) < 0.008 and abs(rad_h) < abs(rad_a) / 3, errs
    assert rms_h < 1.25 * rms_a, errs
    # the tangent-plane affine warp (`klt.template_warp: tangent_affine`) takes out the lens'
    # part of the second-order terms (not the plane's perspective): between the two, no noisier
    rad_t, rms_t = errs["tangent_affine"]
    assert rad_a < rad_t < -0.002 and abs(rad_t) < 0.75 * abs(rad_a), errs
    assert rms_t < 1.1 * rms_a, errs
