"""pycolmap's own structure-from-motion on the same images, as a reference for mvba.

SIFT extraction -> sequential (or exhaustive) matching -> the rig configuration from mvba's
calibration (`apply_rig_config`: camera 0 the reference sensor, every camera's intrinsics and
cam_from_rig as known values) -> incremental mapping. The rig extrinsics are held by default
(``refine_rig: false``) so that, as in mvba, the calibrated metric baseline fixes the scale;
intrinsics start at the calibration and are refined the COLMAP way (focal length and extra
parameters). EUCM's beta > 1 is flagged as "bogus" by COLMAP's mapper unless
``max_extra_param`` is raised, which is done automatically (twice the largest extra parameter).

COLMAP's chatter (glog, Ceres) is captured into ``<out>/colmap_reference.log``, never printed.
Failure to register images is an `EstimationError` with a one-line message; nothing outside
``<out>`` is touched.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from mvba.errors import ConfigError, EstimationError, InputError
from mvba.io.colmap import (check_colmap_models, colmap_rig_frame_offset, from_colmap_rigid,
                            native_output_captured, split_image_name, to_colmap_rigid)

logger = logging.getLogger(__name__)

__all__ = ["ReferenceConfig", "ReferenceResult", "run_reference", "find_images"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".tif", ".tiff", ".bmp")


@dataclass
class ReferenceConfig:
    """pycolmap's reference pipeline (SIFT + matching + incremental mapping)."""
    matcher: Literal["sequential", "exhaustive"] = "sequential"  # image pairing
    overlap: int = 5                       # sequential: neighbouring images matched (per camera)
    max_num_features: int = 2048           # SIFT features per image
    use_rig: bool = True                   # apply mvba's calibrated rig (apply_rig_config)
    refine_rig: bool = False               # let COLMAP refine sensor_from_rig (changes scale)
    refine_intrinsics: bool = True         # let COLMAP refine focal length + extra params
    max_extra_param: float = 0.0           # COLMAP's "bogus camera" bound; 0: automatic
    min_num_matches: int = 15              # minimum matches of an image pair
    init_min_tri_angle_deg: float = 4.0    # initial pair triangulation angle (COLMAP: 16)
    init_num_trials: int = 30              # initial pairs tried before giving up (COLMAP: 200)
    max_runtime_s: int = 900               # s: mapping is stopped after this (-1: no limit)
    ba_global_max_iterations: int = 25     # Ceres iterations per global BA (COLMAP: -1 = 100)
    ba_global_max_refinements: int = 2     # global BA refinement rounds (COLMAP: 5)
    num_threads: int = -1                  # -1: all cores
    seed: int = 0                          # COLMAP's PRNG seed
    frames: Literal["keyframes", "all"] = "keyframes"  # frame sets whose images are used

    def validate(self) -> None:
        if self.overlap < 1:
            raise ConfigError(f"reference.overlap must be >= 1, found {self.overlap}")
        if self.max_num_features < 100:
            raise ConfigError(f"reference.max_num_features must be >= 100, found "
                              f"{self.max_num_features}")


@dataclass
class ReferenceResult:
    """Reference poses in mvba's rig convention (NaN where the frame set was not registered)."""
    rig_from_world_R: np.ndarray           # (F,3,3)
    rig_from_world_t: np.ndarray           # (F,3)
    registered: np.ndarray                 # (F,) bool
    num_images: int
    num_registered_images: int
    num_points: int
    mean_reprojection_error_px: float
    num_models: int
    times: dict = field(default_factory=dict)
    model_path: str = ""
    log_path: str = ""

    def summary(self) -> dict:
        return {"num_images": self.num_images,
                "num_registered_images": self.num_registered_images,
                "num_registered_frame_sets": int(self.registered.sum()),
                "num_points": self.num_points,
                "mean_reprojection_error_px": self.mean_reprojection_error_px,
                "num_models": self.num_models, "times": self.times,
                "model_path": self.model_path, "log_path": self.log_path}


def find_images(sequence_dir: Path, camera_names: list[str], frame_names: list[str]
                ) -> dict[tuple[int, int], str]:
    """(camera index, frame index) -> image path relative to `sequence_dir` for existing files."""
    out = {}
    for c, cam in enumerate(camera_names):
        folder = sequence_dir / cam
        if not folder.is_dir():
            continue
        by_stem = {}
        for p in folder.iterdir():
            if p.suffix.lower() in IMAGE_SUFFIXES:
                by_stem.setdefault(p.stem, p.name)
        for f, name in enumerate(frame_names):
            if name in by_stem:
                out[(c, f)] = f"{cam}/{by_stem[name]}"
    return out


def _max_extra_param(cfg: ReferenceConfig, rig) -> float:
    if cfg.max_extra_param > 0:
        return float(cfg.max_extra_param)
    import pycolmap as pc

    m = 1.0
    for rc in rig.cameras:
        cam = pc.Camera(camera_id=1, model=rc.camera.model_name, width=int(rc.camera.width),
                        height=int(rc.camera.height), params=rc.camera.colmap_params())
        extra = np.asarray(rc.camera.params)[list(cam.extra_params_idxs())]
        if extra.size:
            m = max(m, 2.0 * float(np.max(np.abs(extra))))
    return m


def run_reference(model, sequence_dir: str | Path, out_dir: str | Path,
                  config: ReferenceConfig | None = None, progress=None) -> ReferenceResult:
    """Run pycolmap's SfM on the images of `model`'s frame sets under `sequence_dir`.

    Writes ``database.db``, ``sparse/`` (the largest model) and ``colmap_reference.log`` into
    `out_dir` (created). `InputError` when the images are missing, `EstimationError` when
    pycolmap registers fewer than 2 frame sets.
    """
    import pycolmap as pc

    cfg = config or ReferenceConfig()
    cfg.validate()
    sequence_dir = Path(sequence_dir)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rig = model.rig
    check_colmap_models(rig)        # COLMAP's own pipeline: no stand-in (DOUBLE_SPHERE)
    use, names = _reference_images(model, sequence_dir, cfg)
    log_path = out_dir / "colmap_reference.log"
    log_path.write_text("", encoding="utf-8")
    db_path = out_dir / "database.db"
    if db_path.exists():
        db_path.unlink()
    times = {}
    pc.set_random_seed(int(cfg.seed))

    t0 = time.perf_counter()
    _extract_features(pc, cfg, rig, db_path, sequence_dir, names, log_path)
    times["extract_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    if cfg.use_rig:
        _apply_rig(pc, rig, db_path, log_path)
    _match(pc, cfg, db_path, log_path)
    times["match_s"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    sparse = out_dir / "sparse"
    sparse.mkdir(exist_ok=True)
    recs = _incremental_mapping(pc, cfg, rig, db_path, sequence_dir, sparse, log_path)
    times["map_s"] = time.perf_counter() - t2
    times["total_s"] = times["extract_s"] + times["match_s"] + times["map_s"]
    if not recs:
        raise EstimationError(f"pycolmap registered no images of {len(names)} (no initial pair "
                              f"found); see {log_path}")
    best_id, rec = max(recs.items(), key=lambda kv: kv[1].num_reg_images())
    R, t, reg = _rig_poses(model, rec)
    if reg.sum() < 2:
        raise EstimationError(f"pycolmap registered only {int(reg.sum())} frame set(s) of "
                              f"{int(use.sum())}; see {log_path}")
    model_path = sparse / str(best_id)
    return ReferenceResult(
        rig_from_world_R=R, rig_from_world_t=t, registered=reg, num_images=len(names),
        num_registered_images=int(rec.num_reg_images()), num_points=int(rec.num_points3D()),
        mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()),
        num_models=len(recs), times=times, model_path=str(model_path), log_path=str(log_path))


def _reference_images(model, sequence_dir: Path, cfg: ReferenceConfig
                      ) -> tuple[np.ndarray, list[str]]:
    """(F,) bool frame sets used, and their image names (sorted, relative to the sequence)."""
    rig = model.rig
    F = model.num_frames
    if cfg.frames == "keyframes":
        use = np.zeros(F, bool)
        use[model.keyframes] = True
    else:
        use = np.ones(F, bool)
    images = find_images(sequence_dir, rig.names, model.frame_names)
    images = {k: v for k, v in images.items() if use[k[1]]}
    if not images:
        raise InputError(f"{sequence_dir}: no images of the model's frame sets found "
                         f"(expected {rig.names[0]}/{model.frame_names[0]}.png ...); the "
                         "reference needs image folders (not videos)")
    return use, sorted(images.values())


def _extract_features(pc, cfg: ReferenceConfig, rig, db_path: Path, sequence_dir: Path,
                      names: list[str], log_path: Path) -> None:
    """1. SIFT, one camera per folder (started at camera 0's calibration)."""
    reader = pc.ImageReaderOptions()
    reader.camera_model = rig.cameras[0].camera.model_name
    reader.camera_params = ",".join(f"{v:.10g}" for v in rig.cameras[0].camera.colmap_params())
    ext = pc.FeatureExtractionOptions()
    ext.sift.max_num_features = int(cfg.max_num_features)
    ext.num_threads = int(cfg.num_threads)
    try:
        with native_output_captured(log_path):
            pc.extract_features(str(db_path), str(sequence_dir), image_names=names,
                                camera_mode=pc.CameraMode.PER_FOLDER, reader_options=reader,
                                extraction_options=ext, device=pc.Device.cpu)
    except Exception as e:
        raise EstimationError(f"pycolmap feature extraction failed ({e}); see {log_path}") \
            from None


def _apply_rig(pc, rig, db_path: Path, log_path: Path) -> None:
    """2. The rig configuration: calibrated intrinsics and cam_from_rig, camera 0 the
    reference sensor."""
    rc_list = []
    A_inv = colmap_rig_frame_offset(rig).inverse()
    for c, rcam in enumerate(rig.cameras):
        r = pc.RigConfigCamera()
        r.image_prefix = f"{rcam.name}/"
        r.ref_sensor = c == 0
        if c > 0:
            r.cam_from_rig = to_colmap_rigid(rcam.cam_from_rig @ A_inv)
        r.camera = pc.Camera(camera_id=c + 1, model=rcam.camera.model_name,
                             width=int(rcam.camera.width), height=int(rcam.camera.height),
                             params=rcam.camera.colmap_params())
        r.camera.has_prior_focal_length = True
        rc_list.append(r)
    rcfg = pc.RigConfig()
    rcfg.cameras = rc_list
    try:
        with native_output_captured(log_path):
            with pc.Database.open(str(db_path)) as db:
                pc.apply_rig_config([rcfg], db)
    except Exception as e:
        raise EstimationError(f"pycolmap could not apply the rig configuration ({e}); "
                              f"see {log_path}") from None


def _match(pc, cfg: ReferenceConfig, db_path: Path, log_path: Path) -> None:
    """3. Matching: sequential (with rig expansion) or exhaustive."""
    mopt = pc.FeatureMatchingOptions()
    mopt.num_threads = int(cfg.num_threads)
    try:
        with native_output_captured(log_path):
            if cfg.matcher == "exhaustive":
                pc.match_exhaustive(str(db_path), matching_options=mopt, device=pc.Device.cpu)
            else:
                po = pc.SequentialPairingOptions()
                po.overlap = int(cfg.overlap)
                po.expand_rig_images = bool(cfg.use_rig)
                po.loop_detection = False            # (pycolmap's default) no vocabulary tree
                pc.match_sequential(str(db_path), matching_options=mopt, pairing_options=po,
                                    device=pc.Device.cpu)
    except Exception as e:
        raise EstimationError(f"pycolmap matching failed ({e}); see {log_path}") from None


def _mapping_options(pc, cfg: ReferenceConfig, rig):
    """pycolmap.IncrementalPipelineOptions from the config (extra-parameter bound automatic)."""
    opts = pc.IncrementalPipelineOptions()
    opts.num_threads = int(cfg.num_threads)
    opts.random_seed = int(cfg.seed)
    opts.min_num_matches = int(cfg.min_num_matches)
    opts.init_num_trials = int(cfg.init_num_trials)
    opts.max_runtime_seconds = int(round(cfg.max_runtime_s))
    opts.ba_global_max_num_iterations = int(cfg.ba_global_max_iterations)
    opts.ba_global_max_refinements = int(cfg.ba_global_max_refinements)
    opts.ba_refine_sensor_from_rig = bool(cfg.refine_rig)
    opts.ba_refine_focal_length = bool(cfg.refine_intrinsics)
    opts.ba_refine_extra_params = bool(cfg.refine_intrinsics)
    mx = _max_extra_param(cfg, rig)
    opts.max_extra_param = mx
    mapper = opts.mapper
    mapper.max_extra_param = mx
    mapper.init_min_tri_angle = float(cfg.init_min_tri_angle_deg)
    opts.mapper = mapper
    tri = opts.triangulation
    tri.max_extra_param = mx
    opts.triangulation = tri
    return opts


def _incremental_mapping(pc, cfg: ReferenceConfig, rig, db_path: Path, sequence_dir: Path,
                         sparse: Path, log_path: Path) -> dict:
    """4. Incremental mapping into `sparse`: {model id: pycolmap.Reconstruction}."""
    opts = _mapping_options(pc, cfg, rig)
    try:
        with native_output_captured(log_path):
            return pc.incremental_mapping(str(db_path), str(sequence_dir), str(sparse), opts)
    except Exception as e:
        raise EstimationError(f"pycolmap incremental mapping failed ({e}); see {log_path}") \
            from None


def _rig_poses(model, rec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rig_from_world (F,3,3), (F,3) (NaN where not registered) and (F,) registered, from the
    lowest-index registered camera of each frame set:
    rig_from_world = cam_from_rig[c]^-1 @ cam_from_world."""
    rig = model.rig
    C, F = len(rig), model.num_frames
    R = np.full((F, 3, 3), np.nan)
    t = np.full((F, 3), np.nan)
    reg = np.zeros(F, bool)
    name_to_frame = {n: i for i, n in enumerate(model.frame_names)}
    cam_index = {n: c for c, n in enumerate(rig.names)}
    best_cam = np.full(F, C)
    for _iid, im in rec.images.items():
        if not im.has_pose:
            continue
        folder, stem = split_image_name(im.name)
        c = cam_index.get(folder)
        f = name_to_frame.get(stem)
        if c is None or f is None or c >= best_cam[f]:
            continue
        pose = rig.cameras[c].cam_from_rig.inverse() @ from_colmap_rigid(im.cam_from_world())
        R[f], t[f] = pose.rotation_matrix, pose.translation
        reg[f] = True
        best_cam[f] = c
    return R, t, reg
