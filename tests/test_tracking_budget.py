"""Bounded cost of `mvba track`: the fast field-of-view mask, the feature budget, the
vectorised detection mask and association plan, the photo-like texture input of the renderer."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from mvba.cameras import camera_from_colmap
from mvba.tracking.config import DetectConfig
from mvba.tracking.klt import Grid, block_discs, detect_bucketed, feature_budget
from mvba.tracking.tracker import CamState, feature_shapes, plan_matches


def _random_camera(rng, model: str):
    W, H = int(rng.integers(160, 400)), int(rng.integers(120, 300))
    f = rng.uniform(0.25, 0.6) * W
    cx, cy = W / 2 + rng.uniform(-0.2, 0.2) * W, H / 2 + rng.uniform(-0.2, 0.2) * H
    if model == "OPENCV_FISHEYE":
        params = [f, f * rng.uniform(0.97, 1.03), cx, cy, *rng.uniform(-0.02, 0.02, 4)]
        angle = math.radians(rng.uniform(60, 100))
    elif model == "EUCM":
        params = [f, f * rng.uniform(0.97, 1.03), cx, cy, rng.uniform(0.3, 0.75),
                  rng.uniform(0.8, 1.3)]
        angle = math.radians(rng.uniform(60, 100))
    elif model == "PINHOLE":
        params = [f, f * rng.uniform(0.9, 1.1), cx, cy]
        angle = math.radians(rng.uniform(20, 60))
    else:
        params = [f, f, cx, cy, rng.uniform(-0.3, 0.0), rng.uniform(0.0, 0.08),
                  *rng.uniform(-1e-3, 1e-3, 2)]
        angle = math.radians(rng.uniform(20, 50))
    try:
        return camera_from_colmap(model, W, H, params, angle)
    except ValueError:                    # past the model's own limit: its default
        return camera_from_colmap(model, W, H, params, None)


@pytest.mark.parametrize("model", ["OPENCV_FISHEYE", "EUCM", "PINHOLE", "OPENCV"])
def test_fast_valid_mask_equals_the_per_pixel_test(model):
    rng = np.random.default_rng(hash(model) % 2 ** 32)
    fast_used = 0
    for _ in range(12):
        cam = _random_camera(rng, model)
        exact = cam.valid_mask_exact()
        fast_used += cam._valid_mask_from_boundary() is not None
        np.testing.assert_array_equal(cam.valid_mask(), exact)
    assert fast_used >= 10          # the fast path is the one used, not the fallback


def test_fast_valid_mask_is_fast_on_the_uav_cameras():
    import time

    from mvba.rig import Rig

    rig = Rig.load("sample_data/uav/rig.yaml")
    cam = rig.cameras[0].camera
    t0 = time.process_time()
    fast = cam.valid_mask()
    t1 = time.process_time()
    exact = cam.valid_mask_exact()
    t2 = time.process_time()
    np.testing.assert_array_equal(fast, exact)
    assert t1 - t0 < 0.5 * (t2 - t1)


def test_feature_budget_default_follows_the_image_size():
    cfg = DetectConfig()
    assert feature_budget(752, 480, cfg) == 360
    assert feature_budget(1280, 800, cfg) == 1024
    assert feature_budget(188, 120, cfg) == 360          # the grid's capacity + 25 %
    cfg.max_per_cell = 4
    assert feature_budget(376, 240, cfg) == 480
    cfg.max_features = 100
    assert feature_budget(752, 480, cfg) == 100


def test_block_discs_matches_drawn_circles():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-5, 205, (60, 2)).astype(np.float32)
    a = np.full((150, 200), 255, np.uint8)
    block_discs(a, pts, 8)
    xy = np.rint(pts).astype(int)
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < 200) & (xy[:, 1] >= 0) & (xy[:, 1] < 150)
    assert inside.sum() > 40
    b = np.full((150, 200), 255, np.uint8)
    for x, y in xy[inside]:             # (points off the image: no feature can be there)
        cv2.circle(b, (int(x), int(y)), 8, 0, -1)
    np.testing.assert_array_equal(a, b)


def test_detection_keeps_the_budget_and_the_cells():
    rng = np.random.default_rng(1)
    img = np.clip(128 + 60 * cv2.GaussianBlur(rng.standard_normal((240, 320)), (0, 0), 1.5)
                  * 4, 0, 255).astype(np.uint8)
    mask = np.full(img.shape, 255, np.uint8)
    cfg = DetectConfig()
    grid = Grid(320, 240, *cfg.grid)
    free = detect_bucketed(img, mask, np.zeros((0, 2)), grid, cfg)
    assert len(free) == grid.n * cfg.max_per_cell       # dense texture fills every cell
    few = detect_bucketed(img, mask, np.zeros((0, 2)), grid, cfg, budget=50)
    assert len(few) == 50
    # the strongest 50 of the bucketed set, in the same order
    np.testing.assert_array_equal(few, free[:50])
    existing = free[:40]
    more = detect_bucketed(img, mask, existing, grid, cfg, budget=60)
    assert len(more) == 20
    assert np.min(np.linalg.norm(more[:, None] - existing[None], axis=2)) >= \
        cfg.min_distance_px - 1


def _state(pts, ids, born):
    st = CamState(feature_shapes(4, False, 0))
    n = len(pts)
    st.append(pts=np.asarray(pts, np.float32), ids=np.asarray(ids), born=np.asarray(born),
              assoc=np.zeros(n), tried=np.zeros(n), quality=np.ones(n),
              A=np.broadcast_to(np.eye(2), (n, 2, 2)), tmpl=np.zeros((n, 4)),
              tgrad=np.zeros((n, 4, 2)), G=np.zeros((n, 6, 4)))
    return st


def test_association_plan_cases():
    from mvba.tracking.tracker import plan_matches_in_order

    t = 10
    # A: features 0..4 (ids 100..104); 0-2 born now, 3-4 old
    sa = _state([[50, 50], [60, 60], [70, 70], [80, 80], [90, 90]], [100, 101, 102, 103, 104],
                [t, t, t, 3, 3])
    # B: a new feature near match 0, an old one near match 1, two far away, and one already
    # holding id 104
    sb = _state([[20, 20], [40, 41], [150, 150], [300, 200], [5, 5]], [200, 201, 202, 203, 104],
                [t, 4, 4, 4, 4])
    q = np.array([[20.5, 20.0],     # 0 -> B0 (new): B0 adopts id 100
                  [40.0, 40.0],     # 1 (new) -> B1 (old): A1 adopts id 201, moves
                  [100.0, 100.0],   # 2: far from all: a new feature of B with id 102
                  [240.0, 40.0],    # 3 (old): far from all: a new feature with id 103
                  [200.0, 120.0]])  # 4: id 104 already in B: nothing
    ia = np.arange(5)
    warp = np.broadcast_to(2 * np.eye(2), (5, 2, 2))
    free_b = np.ones(5, bool)
    grid = Grid(320, 240, 12, 8)
    mask = np.full((240, 320), 255, np.uint8)
    for plan in (plan_matches(sa, sb, free_b, ia, q, warp, t, 2.0, grid, 6, 10, mask),
                 plan_matches_in_order(sa, sb, free_b, ia, q, warp, t, 2.0, grid, 6, 10, mask)):
        assert plan.adopt_b.tolist() == [True, False, False, False, False]
        assert plan.adopt_a.tolist() == [False, True, False, False, False]
        assert plan.new.tolist() == [False, False, True, True, False]
        assert plan.partner[0] == 0 and plan.partner[1] == 1
        # A1 moves by warp^-1 (B1 - q1) = (0, 1) / 2
        np.testing.assert_allclose(plan.moved_a_pix, [[60.0, 60.5]])
    # the budget: room for one new feature only (the first in order)
    plan = plan_matches(sa, sb, free_b, ia, q, warp, t, 2.0, grid, 6, 1, mask)
    assert plan.new.tolist() == [False, False, True, False, False] and plan.adopt_b[0]
    # a second match wanting B1 (match 3 moved next to it): decided in order; B1 is taken
    # by match 1, so match 3 (no other free feature within 2 px) starts a new feature
    q[3] = [41.2, 40.0]
    plan = plan_matches(sa, sb, free_b, ia, q, warp, t, 2.0, grid, 6, 10, mask)
    assert plan.adopt_a.tolist() == [False, True, False, False, False]
    assert plan.new.tolist() == [False, False, True, True, False]


def test_association_plan_vectorised_equals_in_order():
    from mvba.tracking.tracker import plan_matches_in_order

    rng = np.random.default_rng(11)
    grid = Grid(320, 240, 12, 8)
    mask = np.full((240, 320), 255, np.uint8)
    mask[:, :20] = 0
    t, merged, started = 7, 0, 0
    for _ in range(200):
        na, nb = rng.integers(5, 40), rng.integers(0, 40)
        H = int(rng.integers(1, min(20, na) + 1))
        sa = _state(rng.uniform(0, 320, (na, 2)), rng.permutation(1000)[:na],
                    rng.choice([t, 2], na))
        shared = min(nb - nb // 2, na)                   # ids B shares with A
        ids_b = np.r_[rng.permutation(np.arange(1000, 2000))[:nb - shared],
                      rng.choice(sa.ids, shared, replace=False)]
        sb = _state(rng.uniform(0, 320, (nb, 2)) * [1, 0.75], ids_b, rng.choice([t, 2], nb))
        ia = rng.choice(na, H, replace=False)
        q = np.where(rng.uniform(size=(H, 1)) < 0.6,
                     sb.pts[rng.integers(0, max(nb, 1), H)] + rng.normal(0, 1.0, (H, 2))
                     if nb else rng.uniform(0, 240, (H, 2)), rng.uniform(0, 240, (H, 2)))
        warp = np.eye(2) + rng.normal(0, 0.2, (H, 2, 2))
        free_b = rng.uniform(size=nb) < 0.8
        room = int(rng.integers(0, 30))
        a = plan_matches(sa, sb, free_b, ia, q, warp, t, 2.0, grid, 6, room, mask)
        b = plan_matches_in_order(sa, sb, free_b, ia, q, warp, t, 2.0, grid, 6, room, mask)
        for k in ("adopt_b", "adopt_a", "new"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
        np.testing.assert_allclose(a.moved_a_pix, b.moved_a_pix, atol=1e-9)
        used = a.adopt_a | a.adopt_b
        np.testing.assert_array_equal(a.partner[used], b.partner[used])
        merged += int(used.sum())
        started += int(a.new.sum())
    assert merged > 150 and started > 150          # both kinds of decision were exercised


def test_photo_texture_and_retextured_world():
    from mvba.synthetic import textures as tx
    from mvba.synthetic.render import retextured
    from mvba.synthetic.stage import load_world

    a = tx.photo_texture(np.random.default_rng(5), 256)
    b = tx.photo_texture(np.random.default_rng(5), 256)
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.uint8 and a.shape == (256, 256) and a.std() > 30
    # edges everywhere: the gradient is strong over most of the texture
    g = np.hypot(cv2.Sobel(a, cv2.CV_32F, 1, 0), cv2.Sobel(a, cv2.CV_32F, 0, 1))
    assert np.mean(g > 40) > 0.1
    world = load_world("sample_data/uav")
    w2 = retextured(world, {"ground": a})
    assert w2.atlas is not world.atlas and world.atlas.size(world.tex["ground"]) == (2048, 2048)
    assert w2.atlas.size(w2.tex["ground"]) == (256, 256)
    o = np.array([[0.0, 0.0, 5.0]])
    d = np.array([[0.1, 0.0, -1.0]])
    np.testing.assert_array_equal(w2.cast(o, d)[0], world.cast(o, d)[0])   # same geometry
    with pytest.raises(ValueError, match="unknown textures"):
        retextured(world, {"sky": a})


def test_texture_from_image(tmp_path):
    from mvba.errors import InputError
    from mvba.synthetic import textures as tx

    img = (np.arange(64 * 48 * 3) % 251).astype(np.uint8).reshape(48, 64, 3)
    cv2.imwrite(str(tmp_path / "t.png"), img)
    t = tx.texture_from_image(tmp_path / "t.png", (128, 96))
    assert t.shape == (96, 128) and t.dtype == np.uint8
    with pytest.raises(InputError, match="cannot read the texture image"):
        tx.texture_from_image(tmp_path / "missing.png", 64)
