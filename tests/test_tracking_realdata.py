"""`mvba track` on real fisheye images from ../shared/data (skipped where the folder is absent).

The images are linked (symlinks in a temporary folder), never copied into the repository.
- fisheye_rig_frame_kalibr: one synchronised frame of a 4-fisheye car rig. No calibration is
  shipped; the rig used here approximates its unified (Mei) models by EUCM (alpha = xi / (1+xi),
  beta = 1, f = f_mei / (1 + xi), distortion ignored): good enough for masks and detection, not
  for association (which finds nothing with it, and must not invent matches).
- fisheye185_mono_camodocal: 63 calibration images of one ~185 deg camera taken as a sequence
  (the board moves between shots; the garage stays): KLT / forward-backward statistics. The
  camera is the OpenCV KB4 fit quoted in ../shared/data/README.md.
"""
from __future__ import annotations

import os
import re

import numpy as np
import pytest

from mvba.cameras import camera_from_colmap
from mvba.geometry import Rigid3
from mvba.rig import Rig, RigCamera
from mvba.tracking import load_tracks, track
from mvba.tracking.klt import fov_mask

pytestmark = pytest.mark.realdata

# (xi, fu, fv, cu, cv, vehicle_from_camera quaternion xyzw, translation) from pipeline.info
KALIBR = {
    "front": (2.08685514589, 1291.5401445, 1293.30949252, 668.470297131, 407.046502189,
              (0.456161139791, -0.460656536115, 0.540378061222, 0.536380575054),
              (3.5857441246, 0.1335050543, 0.5876957529)),
    "left": (2.04856460301, 1270.72641791, 1267.52841185, 652.347198843, 386.798720172,
             (0.890660106733, -0.00411498861608, 0.00908276565196, 0.454560385959),
             (2.1286692038, 1.1058196974, 0.9295545137)),
    "rear": (2.13747506603, 1320.76392529, 1329.68118797, 662.150326434, 407.663308367,
             (0.481080636203, 0.484885627749, -0.519193223088, 0.513698108411),
             (-0.4291296334, 0.0995101184, 0.8552963525)),
    "right": (1.99276816779, 1245.52706251, 1250.09542488, 645.083367295, 397.488177419,
              (0.0260815193269, -0.894174849736, 0.446718723853, 0.0146107581239),
              (2.0772429129, -0.8544574605, 0.9576435289)),
}


def _kalibr_sequence(shared_data, tmp_path):
    src = shared_data / "fisheye_rig_frame_kalibr"
    if not src.is_dir():
        pytest.skip(f"{src} is absent")
    cams = []
    for name, (xi, fu, fv, cu, cv, q, t) in KALIBR.items():
        cam = camera_from_colmap("EUCM", 1280, 800,
                                 [fu / (1 + xi), fv / (1 + xi), cu, cv, xi / (1 + xi), 1.0],
                                 max_ray_angle=np.radians(95))
        vehicle_from_cam = Rigid3(np.array([q[3], q[0], q[1], q[2]]) / np.linalg.norm(q),
                                  np.array(t))
        cams.append(RigCamera(name, cam, vehicle_from_cam.inverse(), 1.0))
        (tmp_path / "seq" / name).mkdir(parents=True)
        os.symlink(src / f"im_{name}.jpg", tmp_path / "seq" / name / "000000.jpg")
    rig = Rig(cams, [(0, 1), (2, 3), (1, 2), (3, 0)])
    rig.save(tmp_path / "seq" / "rig.yaml")
    return tmp_path / "seq", rig


def test_real_rig_frame_detection_spreads_over_every_image(shared_data, tmp_path):
    seq, rig = _kalibr_sequence(shared_data, tmp_path)
    t = load_tracks(track(None, seq, None, tmp_path / "out", preview_dir=tmp_path / "prev"))
    s = t.stats["summary"]
    assert t.camera_names == ["front", "left", "rear", "right"]
    assert t.stats["image_sizes"] == [[1280, 800]] * 4
    for c, cam in enumerate(rig.cameras):
        n = s["mean_features_per_camera"][c]
        assert 150 <= n <= 12 * 8 * 3                       # grid cap: 12 x 8 cells x 3
        assert s["mean_occupied_cells"][c] >= 0.75 * s["usable_cells"][c]
        pix = t.pixel[t.camera == c]
        m = fov_mask(cam.camera, 8)
        assert np.all(m[np.rint(pix[:, 1]).astype(int), np.rint(pix[:, 0]).astype(int)] > 0)
    # the approximate calibration must not produce associations by chance
    assert sum(s["new_associations"]) <= 0.02 * len(t)
    assert (tmp_path / "prev" / "frame_000000.png").is_file()


def test_real_fisheye_images_as_a_sequence_fb_statistics(shared_data, tmp_path):
    src = shared_data / "fisheye185_mono_camodocal" / "images"
    if not src.is_dir():
        pytest.skip(f"{src} is absent")
    names = sorted(src.glob("img*.png"), key=lambda p: int(re.findall(r"\d+", p.stem)[0]))
    (tmp_path / "seq" / "cam0").mkdir(parents=True)
    for i, p in enumerate(names):
        os.symlink(p, tmp_path / "seq" / "cam0" / f"{i:06d}.png")
    cam = camera_from_colmap("OPENCV_FISHEYE", 1280, 960,
                             [383.3, 384.4, 639.4, 477.4, 0.0488, -0.0617, 0.0282, -0.0050],
                             max_ray_angle=np.radians(92))
    Rig([RigCamera("cam0", cam, Rigid3.identity(), 1.0)], []).save(tmp_path / "seq" / "rig.yaml")
    t = load_tracks(track(None, tmp_path / "seq", None, tmp_path / "out"))
    assert t.num_frames == len(names) == 63
    pf = {k: np.asarray(v)[:, 0] for k, v in t.stats["per_frame"].items() if k != "model"}
    before = np.r_[0, pf["features"][:-1]][1:]               # features entering each frame
    attempted = before.sum()
    fb, lost = pf["fb_rejected"][1:].sum(), pf["klt_lost"][1:].sum()
    # between these shots the board moves a lot and the garage stays: many tracks fail the
    # forward-backward test, most of the static background survives
    assert 0.05 < fb / attempted < 0.6
    assert lost / attempted < 0.2
    assert 0.3 < pf["tracked"][1:].sum() / attempted < 0.95
    assert np.all(pf["features"] >= 150)
    # no feature on the lens' black border (the model's field of view is larger than it)
    first = t.pixel[t.frame == 0]
    import cv2

    img = cv2.imread(str(names[0]), cv2.IMREAD_GRAYSCALE)
    dark = cv2.erode((cv2.blur(img, (9, 9)) < 12).astype(np.uint8), np.ones((3, 3), np.uint8))
    assert dark[np.rint(first[:, 1]).astype(int), np.rint(first[:, 0]).astype(int)].sum() == 0
