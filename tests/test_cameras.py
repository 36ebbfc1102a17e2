"""Tests of mvba.cameras: round trips, Jacobians, independent references (cv2, pycolmap), the
0.5-pixel COLMAP convention, ray_sigma, valid_mask and input errors.

Cameras are realistic: a 752x480 ~190 degree Kannala-Brandt fisheye (TUM-VI lens polynomial), an
EUCM fisheye (alpha 0.6, beta 1.1) at 190 degrees, and the EuRoC perspective camera with and
without its radial-tangential distortion.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from mvba.cameras import (EUCM, MODEL_NAMES, CameraConfigError, CameraModel, OpenCV,
                          OpenCVFisheye, Pinhole, camera_from_colmap, camera_from_dict)
from mvba.errors import ConfigError

W, H = 752, 480
KB_K = [0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202,
        0.00020293673591811182]                       # TUM-VI 195 deg lens (Kannala-Brandt)
KB_PARAMS = [190.97, 190.42, 372.3, 243.8] + KB_K
EUCM_PARAMS = [189.5, 189.1, 377.1, 236.4, 0.6, 1.1]
PINHOLE_PARAMS = [458.654, 457.296, 367.215, 248.375]  # EuRoC cam0
OPENCV_PARAMS = PINHOLE_PARAMS + [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
FISHEYE_HALF_FOV = math.radians(95.0)                 # 190 degree field of view


def make(name: str, max_ray_angle: float | None = "default") -> CameraModel:
    params = {"OPENCV_FISHEYE": KB_PARAMS, "EUCM": EUCM_PARAMS, "PINHOLE": PINHOLE_PARAMS,
              "OPENCV": OPENCV_PARAMS}[name]
    if max_ray_angle == "default":
        max_ray_angle = FISHEYE_HALF_FOV if name in ("OPENCV_FISHEYE", "EUCM") else None
    return camera_from_colmap(name, W, H, params, max_ray_angle)


FISHEYES = ["OPENCV_FISHEYE", "EUCM"]
ALL = ["OPENCV_FISHEYE", "EUCM", "PINHOLE", "OPENCV"]


def rays_in_cone(rng, n, theta_min, theta_max):
    """n unit rays, uniform on the sphere zone theta_min <= angle <= theta_max."""
    cos_t = rng.uniform(math.cos(theta_max), math.cos(theta_min), n)
    phi = rng.uniform(-math.pi, math.pi, n)
    sin_t = np.sqrt(1.0 - cos_t ** 2)
    return np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=-1)


def angle_between(a, b):
    """Accurate angle between ray arrays (atan2 of |cross| and dot)."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def off_axis(theta, phi):
    return np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi),
                     math.cos(theta)])


# ----------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("name", ALL)
def test_pixel_ray_pixel_round_trip(name):
    cam = make(name)
    rng = np.random.default_rng(1)
    px = rng.uniform([-0.5, -0.5], [W - 0.5, H - 0.5], size=(30000, 2))
    rays, valid = cam.unproject_with_validity(px)
    px = px[valid]
    rays = rays[valid]
    assert len(px) >= 10000
    if name in FISHEYES:
        # add >= 10,000 pixels whose rays lie between 90 degrees and max_ray_angle
        band = rays_in_cone(rng, 10000, math.pi / 2, cam.max_ray_angle)
        extra, ok = cam.project(band)
        assert ok.all()
        px = np.concatenate([px, extra])
        rays = np.concatenate([rays, cam.unproject(extra)])
        assert np.count_nonzero(rays[:, 2] < 0.0) >= 10000
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-15)
    back, ok = cam.project(rays)
    assert ok.all()
    err = np.abs(back - px).max()
    print(f"{name}: pixel->ray->pixel max error {err:.2e} px over {len(px)} pixels")
    assert err <= 1e-6


@pytest.mark.parametrize("name", ALL)
def test_ray_pixel_ray_round_trip(name):
    cam = make(name)
    rng = np.random.default_rng(2)
    rays = rays_in_cone(rng, 10000, 0.0, cam.max_ray_angle)
    if name in FISHEYES:
        rays = np.concatenate([rays, rays_in_cone(rng, 10000, math.pi / 2, cam.max_ray_angle)])
    rays *= rng.uniform(0.1, 10.0, (len(rays), 1))      # any norm
    px, valid = cam.project(rays)
    assert valid.all()
    back = cam.unproject(px)
    err = angle_between(back, rays).max()
    print(f"{name}: ray->pixel->ray max error {err:.2e} rad")
    assert err <= 1e-10


@pytest.mark.parametrize("name", FISHEYES)
def test_fisheye_round_trip_to_model_limit(name):
    """With no cap, the round trip holds to just inside the model's own limit."""
    cam = make(name, None)
    assert cam.max_ray_angle > math.radians(120.0)
    rng = np.random.default_rng(3)
    rays = rays_in_cone(rng, 10000, 0.0, cam.max_ray_angle - 1e-3)
    px, valid = cam.project(rays)
    assert valid.all()
    back_px, ok = cam.project(cam.unproject(px))
    assert ok.all()
    assert np.abs(back_px - px).max() <= 1e-6


def test_unproject_at_principal_point_is_the_axis():
    for name in ALL:
        cam = make(name)
        ray = cam.unproject(cam.params[2:4])
        np.testing.assert_array_equal(ray, [0.0, 0.0, 1.0])
        px, ok = cam.project([0.0, 0.0, 2.0])
        assert ok and np.array_equal(px, cam.params[2:4])


# ----------------------------------------------------------------------------- Jacobians
def numeric_jacobians(cam, ray, h_ray=1e-6):
    ray = np.asarray(ray, dtype=float)
    h = h_ray * np.linalg.norm(ray)
    E = np.eye(3) * h
    plus, _ = cam.project(ray + E)
    minus, _ = cam.project(ray - E)
    d_ray = ((plus - minus) / (2.0 * h)).T                          # (2, 3)
    p = cam.params
    d_par = np.empty((2, len(p)))
    for j in range(len(p)):
        hj = 1e-6 * max(1.0, abs(p[j]))
        dp = np.zeros(len(p))
        dp[j] = hj
        up = cam.with_params(p + dp).project(ray)[0]
        um = cam.with_params(p - dp).project(ray)[0]
        d_par[:, j] = (up - um) / (2.0 * hj)
    return d_ray, d_par


def jacobian_test_rays(cam):
    """(label, ray): at the axis, 1e-8 rad from it, mid-field, near the FOV edge (+ past 90)."""
    edge = cam.max_ray_angle - 1e-4
    rays = [("axis", np.array([0.0, 0.0, 1.0])),
            ("axis*3.7", np.array([0.0, 0.0, 3.7])),
            ("1e-8 rad, phi 0", off_axis(1e-8, 0.0)),
            ("1e-8 rad, phi 2.1", 2.5 * off_axis(1e-8, 2.1)),
            ("1e-8 rad, phi -0.7", off_axis(1e-8, -0.7)),
            ("0.03 rad (series branch)", off_axis(0.03, 0.4)),
            ("0.07 rad (direct branch)", off_axis(0.07, -2.0)),
            ("mid-field", 0.6 * off_axis(0.5 * cam.max_ray_angle, 0.9)),
            ("near edge phi 0.3", off_axis(edge, 0.3)),
            ("near edge phi -2.5", 4.0 * off_axis(edge, -2.5))]
    if cam.max_ray_angle > math.pi / 2:
        rays.append(("92 deg", off_axis(math.radians(92.0), 1.2)))
    return rays


@pytest.mark.parametrize("name", ALL)
def test_jacobians_against_central_differences(name):
    cam = make(name)
    worst_ray = worst_par = 0.0
    for label, ray in jacobian_test_rays(cam):
        px, valid, d_ray, d_par = cam.project_with_jacobians(ray)
        assert valid, label
        assert np.all(np.isfinite(d_ray)) and np.all(np.isfinite(d_par)), label
        n_ray, n_par = numeric_jacobians(cam, ray)
        e_ray = np.linalg.norm(d_ray - n_ray) / np.linalg.norm(n_ray)
        e_par = np.linalg.norm(d_par - n_par) / np.linalg.norm(n_par)
        worst_ray, worst_par = max(worst_ray, e_ray), max(worst_par, e_par)
        assert e_ray <= 1e-6, f"{name} {label}: d_pixel_d_ray relative error {e_ray:.2e}"
        assert e_par <= 1e-6, f"{name} {label}: d_pixel_d_params relative error {e_par:.2e}"
        # scale invariance: the ray Jacobian annihilates the ray itself
        assert np.abs(d_ray @ ray).max() <= 1e-9 * np.linalg.norm(d_ray) * np.linalg.norm(ray)
    print(f"{name}: max relative Jacobian error ray {worst_ray:.2e}, params {worst_par:.2e}")


@pytest.mark.parametrize("name", ALL)
def test_jacobians_vectorise_and_are_exact_at_axis(name):
    cam = make(name)
    rays = np.stack([r for _, r in jacobian_test_rays(cam)])
    px, valid, d_ray, d_par = cam.project_with_jacobians(rays[None])      # (1, N, 3)
    assert d_ray.shape == (1, len(rays), 2, 3)
    flat = d_ray[0]
    for i, r in enumerate(rays):
        single = cam.project_with_jacobians(r)
        np.testing.assert_allclose(flat[i], single[2], rtol=1e-14, atol=0)
    fx, fy = cam.params[:2]
    _, _, J, Jp = cam.project_with_jacobians([0.0, 0.0, 1.0])
    np.testing.assert_allclose(J, [[fx, 0, 0], [0, fy, 0]], rtol=1e-15, atol=1e-13)
    assert np.all(Jp[:, 4:] == 0.0)           # distortion has no effect on the axis


def test_near_axis_projection_is_continuous():
    """At 1e-8 rad the pixel offset is f * theta to first order (no 0/0 artefacts)."""
    for name in ALL:
        cam = make(name)
        for phi in (0.0, 1.0, -2.0):
            px, _ = cam.project(off_axis(1e-8, phi))
            expected = cam.params[2:4] + cam.params[:2] * 1e-8 * np.array([math.cos(phi),
                                                                             math.sin(phi)])
            np.testing.assert_allclose(px, expected, rtol=0, atol=1e-12)
            ray = cam.unproject(expected)
            assert abs(angle_between(ray, off_axis(1e-8, phi))) <= 1e-15


def test_fisheye_near_axis_equals_a_plain_model_by_complex_step():
    """OPENCV_FISHEYE from 1e-6 to 0.2 rad, across the small-angle series of the pixel
    (theta / sin theta), the ray Jacobian ((sin cos - theta) / sin^3) and unproject
    (sin theta / theta): pixels equal a plain arctan implementation to 1e-13, the ray
    Jacobian its complex-step derivative to 1e-12 (both branches, no step between them), and
    unproject inverts project to 1e-14 rad; at the axis the series give the limits."""
    cam = make("OPENCV_FISHEYE")
    fx, fy, cx, cy, *k = cam.params

    def plain(ray):                 # complex-safe: numpy's arctan and sqrt take complex input
        x, y, z = ray
        r = np.sqrt(x * x + y * y)
        th = np.arctan(r / z)
        t2 = th * th
        td = th * (1 + k[0] * t2 + k[1] * t2 ** 2 + k[2] * t2 ** 3 + k[3] * t2 ** 4)
        return np.array([fx * td * x / r + cx, fy * td * y / r + cy])

    worst = 0.0
    for theta in np.r_[1e-6, 1e-3, np.linspace(0.01, 0.2, 77)]:
        for phi in (0.4, -2.0):
            ray = 1.7 * off_axis(theta, phi)
            px, valid, d_ray, _ = cam.project_with_jacobians(ray)
            assert valid
            ref = plain(ray)
            np.testing.assert_allclose(px - [cx, cy], ref - [cx, cy], rtol=1e-13)
            cs = np.stack([plain(ray + 1e-30j * e).imag / 1e-30 for e in np.eye(3)], axis=1)
            err = np.abs(d_ray - cs).max() / np.abs(cs).max()
            worst = max(worst, err)
            assert err <= 1e-12, (theta, err)
            assert angle_between(cam.unproject(px), ray / 1.7) <= 1e-14
    print(f"worst relative ray-Jacobian error vs complex step {worst:.1e}")
    _, _, J, _ = cam.project_with_jacobians([0.0, 0.0, 1.0])      # the series' limits at 0
    np.testing.assert_array_equal(cam.project([0.0, 0.0, 1.0])[0], [cx, cy])
    np.testing.assert_allclose(J, [[fx, 0, 0], [0, fy, 0]], rtol=1e-15, atol=1e-13)
    np.testing.assert_allclose(cam.unproject([cx, cy]), [0.0, 0.0, 1.0], atol=0)


# ----------------------------------------------------------------------------- references
def test_opencv_fisheye_matches_cv2_fisheye():
    cv2 = pytest.importorskip("cv2")
    cam = make("OPENCV_FISHEYE")
    rng = np.random.default_rng(4)
    rays = np.concatenate([rays_in_cone(rng, 5000, 0.0, math.radians(89.9)),
                           rays_in_cone(rng, 100, 0.0, 1e-6)])
    rays *= rng.uniform(0.5, 20.0, (len(rays), 1))
    fx, fy, cx, cy = cam.params[:4]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    D = np.array(cam.params[4:8])
    ref, jac = cv2.fisheye.projectPoints(rays[:, None, :], np.zeros((3, 1)), np.zeros((3, 1)),
                                         K, D)
    ref = ref[:, 0, :]
    px, valid, d_ray, d_par = cam.project_with_jacobians(rays)
    assert valid.all()
    err = np.abs(px - ref).max()
    print(f"OPENCV_FISHEYE vs cv2.fisheye.projectPoints: max {err:.2e} px")
    assert err <= 1e-6
    # cv2's own analytic Jacobian (columns f, c, k, om, T, alpha); same pixel convention.
    jac = jac.reshape(len(rays), 2, 15)
    sel = np.linalg.norm(rays[:, :2], axis=1) > 1e-3 * np.linalg.norm(rays, axis=1)
    ours_par = d_par[sel]
    ref_par = np.concatenate([jac[sel, :, 0:2], jac[sel, :, 2:4], jac[sel, :, 4:8]], axis=2)
    rel = np.linalg.norm(ours_par - ref_par, axis=(1, 2)) / np.linalg.norm(ref_par, axis=(1, 2))
    assert rel.max() <= 1e-6
    ref_ray = jac[sel, :, 11:14]                # d pixel / d translation = d pixel / d point
    rel = np.linalg.norm(d_ray[sel] - ref_ray, axis=(1, 2)) / np.linalg.norm(ref_ray,
                                                                              axis=(1, 2))
    assert rel.max() <= 1e-6


@pytest.mark.parametrize("name", ALL)
def test_against_pycolmap(name):
    pycolmap = pytest.importorskip("pycolmap")
    cam = make(name)
    ref_cam = pycolmap.Camera(model=name, width=W, height=H, params=cam.colmap_params())
    rng = np.random.default_rng(5)
    top = min(math.radians(85.0), cam.max_ray_angle)
    if name in ("PINHOLE", "OPENCV"):
        top = math.radians(60.0)    # keep pixels within ~1e3 f so that 1e-6 px is meaningful
    rays = np.concatenate([rays_in_cone(rng, 5000, 0.0, top), rays_in_cone(rng, 50, 0.0, 1e-6),
                           np.array([[0.0, 0.0, 1.0]])])
    rays *= rng.uniform(0.5, 20.0, (len(rays), 1))
    px, valid = cam.project(rays)
    assert valid.all()
    ref = ref_cam.img_from_cam(rays) - 0.5      # COLMAP pixel centre (0.5, 0.5) -> mvba (0, 0)
    err = np.abs(px - ref).max()
    print(f"{name} vs pycolmap img_from_cam: max {err:.2e} px")
    assert err <= 1e-6
    # unprojection: pycolmap's bearing for the same (COLMAP-convention) pixels
    ours = cam.unproject(px)
    ref_rays = ref_cam.cam_ray_from_img(px + 0.5)
    ang = angle_between(ours, ref_rays).max()
    print(f"{name} vs pycolmap cam_ray_from_img: max {ang:.2e} rad")
    assert ang * cam.params[0] <= 1e-6


def test_eucm_past_90_degrees_against_pycolmap():
    """pycolmap's EUCM projects rays behind the image plane (check_cheirality=False) like ours."""
    pycolmap = pytest.importorskip("pycolmap")
    cam = make("EUCM")
    ref_cam = pycolmap.Camera(model="EUCM", width=W, height=H, params=cam.colmap_params())
    rays = rays_in_cone(np.random.default_rng(6), 2000, math.radians(85.0), cam.max_ray_angle)
    ref = ref_cam.img_from_cam(rays, check_cheirality=False) - 0.5
    assert np.abs(cam.project(rays)[0] - ref).max() <= 1e-6


def test_opencv_fisheye_past_90_degrees_matches_the_formula():
    """Rays behind the image plane follow theta = angle from the axis (cv2/COLMAP fold them)."""
    cam = make("OPENCV_FISHEYE")
    rays = rays_in_cone(np.random.default_rng(7), 2000, math.radians(90.0), cam.max_ray_angle)
    theta = np.arccos(rays[:, 2])
    fx, fy, cx, cy, k1, k2, k3, k4 = cam.params
    td = theta * (1 + k1 * theta**2 + k2 * theta**4 + k3 * theta**6 + k4 * theta**8)
    rho = np.hypot(rays[:, 0], rays[:, 1])
    ref = np.stack([fx * td * rays[:, 0] / rho + cx, fy * td * rays[:, 1] / rho + cy], -1)
    px, valid = cam.project(rays)
    assert valid.all()
    assert np.abs(px - ref).max() <= 1e-9
    # ... and they land outside the 90-degree circle, not folded back inside it
    r90 = cam.project(off_axis(math.pi / 2, 0.0))[0][0] - cx
    assert np.all(np.hypot((px[:, 0] - cx) / fx, (px[:, 1] - cy) / fy) > r90 / fx)


def test_colmap_half_pixel_convention_is_pinned():
    """mvba: centre of the top-left pixel = (0, 0); COLMAP: (0.5, 0.5). docs/formats.md §1."""
    pycolmap = pytest.importorskip("pycolmap")
    cam = camera_from_colmap("OPENCV_FISHEYE", W, H, [190.0, 190.0, 375.5, 239.5] + KB_K)
    # the principal point of a perfectly centred lens is the image centre in both conventions
    np.testing.assert_array_equal(cam.colmap_params()[2:4], [376.0, 240.0])
    np.testing.assert_array_equal(cam.colmap_params()[[0, 1, 4, 5, 6, 7]],
                                  cam.params[[0, 1, 4, 5, 6, 7]])
    px, _ = cam.project([0.0, 0.0, 1.0])
    np.testing.assert_array_equal(px, [375.5, 239.5])
    ref_cam = pycolmap.Camera(model="OPENCV_FISHEYE", width=W, height=H,
                              params=cam.colmap_params())
    np.testing.assert_allclose(ref_cam.img_from_cam(np.array([[0.0, 0.0, 1.0]]))[0],
                               [376.0, 240.0], atol=1e-12)
    ray = np.array([[0.2, -0.1, 1.0]])
    np.testing.assert_allclose(ref_cam.img_from_cam(ray)[0] - cam.project(ray)[0][0],
                               [0.5, 0.5], atol=1e-9)
    back = OpenCVFisheye.from_colmap_params(W, H, cam.colmap_params())
    np.testing.assert_array_equal(back.params, cam.params)
    same = camera_from_colmap("OPENCV_FISHEYE", W, H, cam.colmap_params(),
                              pixel_convention="colmap")
    assert same == back
    with pytest.raises(ValueError, match="pixel_convention"):
        camera_from_colmap("OPENCV_FISHEYE", W, H, cam.params, pixel_convention="opencv")


# ----------------------------------------------------------------------------- ray_sigma
@pytest.mark.parametrize("name", FISHEYES)
def test_ray_sigma_at_axis_is_pixel_sigma_over_f(name):
    params = list(make(name).params)
    params[1] = params[0]                         # fx = fy = f
    cam = camera_from_colmap(name, W, H, params, FISHEYE_HALF_FOV)
    f = params[0]
    np.testing.assert_allclose(cam.ray_sigma(cam.params[2:4], 0.5), 0.5 / f, rtol=1e-12)
    # fx != fy: root mean of the two axis variances
    cam2 = make(name)
    fx, fy = cam2.params[:2]
    np.testing.assert_allclose(cam2.ray_sigma(cam2.params[2:4], 1.0),
                               math.sqrt(0.5 * (1 / fx**2 + 1 / fy**2)), rtol=1e-12)


@pytest.mark.parametrize("name", ALL)
def test_ray_sigma_matches_numerical_propagation(name):
    """Against sqrt(trace(d ray / d pixel d ray / d pixel^T) / 2) by differencing unproject."""
    cam = make(name)
    rng = np.random.default_rng(8)
    top = cam.max_ray_angle - 1e-2 if name in FISHEYES else math.radians(60.0)
    rays = rays_in_cone(rng, 200, 0.0, top)
    px, _ = cam.project(rays)
    h = 1e-5
    du = (cam.unproject(px + [h, 0]) - cam.unproject(px - [h, 0])) / (2 * h)
    dv = (cam.unproject(px + [0, h]) - cam.unproject(px - [0, h])) / (2 * h)
    ref = 0.7 * np.sqrt(0.5 * (np.sum(du * du, 1) + np.sum(dv * dv, 1)))
    sig = cam.ray_sigma(px, 0.7)
    np.testing.assert_allclose(sig, ref, rtol=1e-6)
    assert sig.shape == (200,)
    assert cam.ray_sigma(px.reshape(20, 10, 2), np.full((20, 10), 0.7)).shape == (20, 10)


def test_ray_sigma_grows_towards_the_fisheye_edge_and_is_inf_outside():
    cam = make("EUCM", None)
    fx, fy = cam.params[:2]
    angles = [0.0, math.radians(100.0), cam.max_ray_angle - 1e-3, cam.max_ray_angle - 1e-5]
    s = cam.ray_sigma(cam.project(np.stack([off_axis(t, 0.3) for t in angles]))[0], 1.0)
    assert s[0] == pytest.approx(math.sqrt(0.5 * (1 / fx**2 + 1 / fy**2)), rel=1e-12)
    # the radial scale d r / d theta vanishes at the model limit: sigma ~ 1 / distance to it
    assert s[1] < s[2] < s[3] and s[3] > 10 * s[2] * 0.9
    # a pixel beyond the EUCM image circle (alpha > 0.5) has no ray: infinite uncertainty
    far = cam.params[2:4] + [10 * fx, 0.0]
    assert np.isinf(cam.ray_sigma(far, 1.0))


# ----------------------------------------------------------------------------- FOV, masks
@pytest.mark.parametrize("name", FISHEYES)
def test_valid_mask_is_the_fov_circle(name):
    cam = make(name)
    mask = cam.valid_mask()
    assert mask.shape == (H, W) and mask.dtype == bool
    # the 95-degree circle, in normalised image coordinates (fx != fy: an ellipse)
    edge, _ = cam.project(off_axis(cam.max_ray_angle, 0.0))
    r_edge = (edge[0] - cam.params[2]) / cam.params[0]
    vv, uu = np.mgrid[0:H, 0:W]
    r = np.hypot((uu - cam.params[2]) / cam.params[0], (vv - cam.params[3]) / cam.params[1])
    inside, outside = r < r_edge * (1 - 1e-9), r > r_edge * (1 + 1e-9)
    assert mask[inside].all() and not mask[outside].any()
    # ~300 px circle, cut by the 480-pixel image height: 60-85 % of the image
    print(f"{name}: valid_mask covers {mask.mean():.3f} of the image")
    assert 0.6 < mask.mean() < 0.85
    assert mask[int(round(cam.params[3])), int(round(cam.params[2]))]
    assert not mask[0, 0] and not mask[-1, -1]


@pytest.mark.parametrize("name", ["PINHOLE", "OPENCV"])
def test_valid_mask_perspective_covers_the_image(name):
    mask = make(name).valid_mask()
    assert mask.shape == (H, W) and mask.all()
    narrow = camera_from_colmap(name, W, H, make(name).params, math.radians(30.0))
    assert 0.2 < narrow.valid_mask().mean() < 0.9


def test_in_image():
    cam = make("PINHOLE")
    px = np.array([[-0.5, -0.5], [W - 0.5, H - 0.5], [-0.51, 3], [3, H - 0.49], [100, 100]])
    np.testing.assert_array_equal(cam.in_image(px), [True, True, False, False, True])
    assert cam.in_image(px.reshape(5, 1, 2)).shape == (5, 1)


@pytest.mark.parametrize("name", ALL)
def test_validity_of_projected_rays(name):
    cam = make(name)
    m = cam.max_ray_angle
    rays = np.stack([off_axis(m - 1e-9, 0.2), off_axis(m + 1e-6, 0.2), [0.0, 0.0, -1.0],
                     [0.0, 0.0, 0.0]])
    px, valid = cam.project(rays)
    np.testing.assert_array_equal(valid, [True, False, False, False])
    assert np.all(np.isfinite(px[:2]))
    assert np.all(np.isnan(px[3]))              # the zero ray has no image


def test_max_ray_angle_defaults_and_caps():
    kb = make("OPENCV_FISHEYE", None)
    assert kb.max_ray_angle == pytest.approx(math.radians(179.0))   # monotone to the hard cap
    assert make("OPENCV_FISHEYE").max_ray_angle == pytest.approx(FISHEYE_HALF_FOV, abs=1e-15)
    # EUCM: the domain boundary z = -w d, w = (1 - alpha) / alpha for alpha > 0.5
    e = make("EUCM", None)
    a, b = EUCM_PARAMS[4:6]
    w = (1 - a) / a
    ray = off_axis(e.max_ray_angle, 0.0)
    d = math.sqrt(b * (ray[0] ** 2 + ray[1] ** 2) + ray[2] ** 2)
    assert ray[2] == pytest.approx(-w * d, abs=1e-12)
    assert math.degrees(e.max_ray_angle) > 130.0
    # a pinhole never reaches 90 degrees
    assert make("PINHOLE").max_ray_angle < math.pi / 2
    # a strongly compressing KB lens: d theta_d / d theta = 0 at the limit, not past it
    strong = camera_from_colmap("OPENCV_FISHEYE", W, H, [190, 190, 375.5, 239.5, -0.05, 0, 0, 0])
    t = strong.max_ray_angle
    assert t == pytest.approx(math.sqrt(1 / 0.15), rel=1e-12)      # 1 + 3 k1 t^2 = 0
    assert strong.model_angle_limit == t
    # radial-tangential lens without k2: r_d stops growing at 1 + 3 k1 r^2 = 0
    o = camera_from_colmap("OPENCV", W, H, PINHOLE_PARAMS + [-0.28, 0.0, 0.0, 0.0])
    assert math.tan(o.max_ray_angle) == pytest.approx(math.sqrt(1 / 0.84), rel=1e-12)


# ----------------------------------------------------------------------------- API, I/O
def test_public_api_and_dict_round_trip():
    assert set(MODEL_NAMES) == {"OPENCV_FISHEYE", "EUCM", "PINHOLE", "OPENCV"}
    classes = {"OPENCV_FISHEYE": OpenCVFisheye, "EUCM": EUCM, "PINHOLE": Pinhole,
               "OPENCV": OpenCV}
    for name in ALL:
        cam = make(name)
        assert isinstance(cam, classes[name]) and cam.model_name == name
        assert cam.width == W and cam.height == H and len(cam.param_names) == len(cam.params)
        d = cam.to_dict()
        assert d["model"] == name and d["params"] == [float(v) for v in cam.params]
        again = camera_from_dict(d)
        assert again.model_name == name and np.array_equal(again.params, cam.params)
        assert again.max_ray_angle == pytest.approx(cam.max_ray_angle, abs=1e-14)
        with pytest.raises(ValueError):
            cam.params[0] = 1.0                 # immutable
        moved = cam.with_params(np.asarray(cam.params) + np.r_[1.0, np.zeros(len(cam.params)
                                                                                - 1)])
        assert moved.params[0] == cam.params[0] + 1 and moved.max_ray_angle == cam.max_ray_angle
    entry = dict(make("EUCM").to_dict(), name="cam0", pixel_sigma=0.5)
    with pytest.raises(CameraConfigError, match="unknown key.*name"):
        camera_from_dict(entry)
    assert camera_from_dict(entry, strict=False).model_name == "EUCM"


def test_shapes_are_preserved():
    cam = make("OPENCV_FISHEYE")
    rays = rays_in_cone(np.random.default_rng(9), 24, 0, 1.5).reshape(2, 3, 4, 3)
    px, valid, jr, jp = cam.project_with_jacobians(rays)
    assert px.shape == (2, 3, 4, 2) and valid.shape == (2, 3, 4)
    assert jr.shape == (2, 3, 4, 2, 3) and jp.shape == (2, 3, 4, 2, 8)
    assert cam.unproject(px).shape == (2, 3, 4, 3)
    p1, v1 = cam.project(rays[0, 0, 0])
    assert p1.shape == (2,) and v1.shape == ()
    assert cam.project(np.zeros((0, 3)))[0].shape == (0, 2)


def test_bad_input_errors():
    cam = make("OPENCV_FISHEYE")
    with pytest.raises(ValueError, match=r"rays must have shape \(\.\.\., 3\)"):
        cam.project(np.ones((5, 2)))
    with pytest.raises(ValueError, match="rays must be finite"):
        cam.project([[0.0, np.nan, 1.0]])
    with pytest.raises(ValueError, match=r"pixels must have shape \(\.\.\., 2\)"):
        cam.unproject(np.ones((5, 3)))
    with pytest.raises(ValueError, match="pixels must be finite"):
        cam.unproject([[np.inf, 1.0]])
    with pytest.raises(ValueError, match="pixel_sigma"):
        cam.ray_sigma([[1.0, 2.0]], 0.0)
    with pytest.raises(ValueError, match="numeric"):
        cam.project([["a", "b", "c"]])
    with pytest.raises(ValueError) as exc:
        camera_from_colmap("OPENCV_FISHEYE", W, H, [190, 190, 375, 240, 0.1])
    msg = str(exc.value)
    assert "OPENCV_FISHEYE" in msg and "8" in msg and "fx, fy, cx, cy, k1, k2, k3, k4" in msg
    assert "got 5" in msg
    with pytest.raises(ValueError) as exc:
        camera_from_colmap("KANNALA", W, H, [1, 2, 3])
    msg = str(exc.value)
    assert "KANNALA" in msg and "OPENCV_FISHEYE (8: fx, fy, cx, cy, k1, k2, k3, k4)" in msg
    assert isinstance(exc.value, ConfigError)   # the CLI reports it as one line
    with pytest.raises(ValueError, match="alpha"):
        camera_from_colmap("EUCM", W, H, [190, 190, 375, 240, 1.5, 1.0])
    with pytest.raises(ValueError, match="beta"):
        camera_from_colmap("EUCM", W, H, [190, 190, 375, 240, 0.5, -1.0])
    with pytest.raises(ValueError, match="focal"):
        camera_from_colmap("PINHOLE", W, H, [0, 190, 375, 240])
    with pytest.raises(ValueError, match="finite"):
        camera_from_colmap("PINHOLE", W, H, [190, np.nan, 375, 240])
    with pytest.raises(ValueError, match="width"):
        camera_from_colmap("PINHOLE", 0, H, PINHOLE_PARAMS)
    with pytest.raises(ValueError, match="height"):
        camera_from_colmap("PINHOLE", W, 480.5, PINHOLE_PARAMS)
    with pytest.raises(ValueError, match="max_ray_angle"):
        camera_from_colmap("EUCM", W, H, EUCM_PARAMS, -1.0)
    with pytest.raises(ValueError, match="max_ray_angle"):
        camera_from_colmap("EUCM", W, H, EUCM_PARAMS, 4.0)
    with pytest.raises(ValueError, match="lacks key"):
        camera_from_dict({"model": "EUCM", "width": W, "height": H})
