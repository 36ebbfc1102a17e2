"""The `mvba simulate` stage: render a rig sequence or a calibration set with ground truth.

Output (docs/formats.md §2, the sequence layout, plus `truth/`)::

    <out>/rig.yaml                 the true rig
    <out>/cam0/000000.png ...      grey uint8 images, black outside the field of view
    <out>/timestamps.txt           one line per frame set, seconds
    <out>/groundtruth.txt          TUM: timestamp tx ty tz qx qy qz qw of world_from_rig
    <out>/truth/rig.yaml           the true rig again (next to the rest of the truth)
    <out>/truth/world.yaml         seed + full scene description (mvba.synthetic.load_world)
    <out>/truth/simulate.yaml      the resolved config that produced the folder
    <out>/truth/landmarks.npz      true homogeneous points and their visibility (landmarks.py)
    <out>/truth/faults.json        with a `faults:` section: what was done to which frame sets
                                   (dropped, missing, dark, fog visibility, blur lengths in px)
    calibration sets also:
    <out>/truth/target.yaml        the target description (configs/targets format)
    <out>/truth/board_poses.txt    TUM: timestamp tx ty tz qx qy qz qw of world_from_board
    <out>/truth/corners.npz        object_points (K,3), ids (K,), pixels (F,C,K,2),
                                   visible (F,C,K), board_from_rig poses, see calibration.py

The folder is written atomically (temporary sibling, then rename) and frames are streamed to
disk. Re-running with the same config on an existing complete folder does nothing.
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import cv2
import numpy as np
import yaml

from mvba.config import load_config, read_yaml, to_dict
from mvba.errors import ConfigError, InputError, OutputError
from mvba.geometry import matrix_to_quat
from mvba.io.atomic import atomic_dir, atomic_write_text
from mvba.rig import Rig
from mvba.synthetic.boards import load_target, validate_target
from mvba.synthetic.calibration import CalibrationSpec, board_poses, corner_truth, room_poses
from mvba.synthetic.gnss import GnssSpec
from mvba.synthetic.faults import FaultPlan, FaultSpec, apply_fog, blur_lengths_render, \
    blur_reproject
from mvba.synthetic.landmarks import (LandmarkPicker, LandmarkSpec, sample_frame_indices,
                                      visibility)
from mvba.synthetic.render import Renderer
from mvba.synthetic.rigs import PRESETS, rig_preset, scale_rig
from mvba.synthetic.trajectories import Trajectory, TrajectorySpec, make_trajectory
from mvba.synthetic.world import FIRST_OBJECT, World, WorldSpec, build_world

logger = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[2]
CONFIG_DIR = REPO_ROOT / "configs" / "simulate"
TARGET_DIR = REPO_ROOT / "configs" / "targets"


@dataclass
class RigSpec:
    """Which rig to simulate."""
    preset: str = "uav4"                 # uav4 | uav4_eucm | stereo2 | mono1
    file: str | None = None              # a rig.yaml to use instead of the preset
    width: int | None = None             # image width override (intrinsics scaled)
    height: int | None = None            # image height override (intrinsics scaled)
    pixel_sigma: float = 0.5             # std of a measured image point written to rig.yaml
    # write the a-priori precision of a realistic calibration into rig.yaml (`sigma` blocks, used
    # as the calibration prior by compare-batch); values: the measured accuracy of the uav4
    # room calibration (docs/calibration.md: focal <= 0.016 %, principal point <= 0.019 px,
    # cam_from_rig <= 0.0039 deg / 0.24 mm); distortion / extra parameters: no std (null)
    calibration_sigma: bool = False
    sigma_focal_rel: float = 1.5e-4      # std of fx, fy relative to their value
    sigma_principal_point_px: float = 0.02   # std of cx, cy (px)
    sigma_rotation_deg: float = 0.004    # std of each cam_from_rig rotation component (deg)
    sigma_translation_mm: float = 0.25   # std of each cam_from_rig translation component (mm)

    def validate(self) -> None:
        if self.file is None and self.preset not in PRESETS:
            raise ConfigError(f"rig.preset must be one of {', '.join(PRESETS)}, "
                              f"found {self.preset!r}")
        for k in ("width", "height"):
            v = getattr(self, k)
            if v is not None and v <= 0:
                raise ConfigError(f"rig.{k} (image size) must be a positive integer, found {v}")
        if (self.width is None) != (self.height is None):
            raise ConfigError("rig.width and rig.height must be given together")
        if self.pixel_sigma <= 0:
            raise ConfigError(f"rig.pixel_sigma must be positive, found {self.pixel_sigma}")
        for k in ("sigma_focal_rel", "sigma_principal_point_px", "sigma_rotation_deg",
                  "sigma_translation_mm"):
            if not getattr(self, k) > 0:
                raise ConfigError(f"rig.{k} must be positive, found {getattr(self, k)}")


@dataclass
class RenderSpec:
    """Image formation."""
    noise_sigma: float = 1.0             # std of additive Gaussian sensor noise (grey levels)
    vignetting: float = 0.15             # brightness loss at the edge of the field of view
    supersample_edges: bool = True       # 2x2 sub-pixel rays where the surface changes
    anisotropy: float = 0.5              # texture footprint: d * pixel_angle / |cos|^anisotropy
    # N x N rays per pixel, each with 1/N of its footprint (a sensor's area integration; N^2
    # times the render time; 1: one ray per pixel, edges per supersample_edges)
    supersample: int = 1
    # Gaussian lens PSF applied to the rendered image before the noise (sigma, px; 0: none)
    psf_sigma_px: float = 0.0
    threads: int = 2                     # cameras rendered in parallel
    png_compression: int = 3             # 0 (fast, large) .. 9 (slow, small)

    def validate(self) -> None:
        if self.noise_sigma < 0:
            raise ConfigError(f"render.noise_sigma must be >= 0, found {self.noise_sigma}")
        if not 0 <= self.vignetting < 1:
            raise ConfigError(f"render.vignetting must be in [0, 1), found {self.vignetting}")
        if not 0 <= self.anisotropy <= 1:
            raise ConfigError(f"render.anisotropy must be in [0, 1], found {self.anisotropy}")
        if not 1 <= self.supersample <= 8:
            raise ConfigError(f"render.supersample must be in 1..8 (rays per pixel side), "
                              f"found {self.supersample}")
        if not 0 <= self.psf_sigma_px <= 5:
            raise ConfigError(f"render.psf_sigma_px must be in [0, 5] px, "
                              f"found {self.psf_sigma_px}")
        if self.threads < 1:
            raise ConfigError(f"render.threads must be >= 1, found {self.threads}")
        if not 0 <= self.png_compression <= 9:
            raise ConfigError(f"render.png_compression must be in 0..9, "
                              f"found {self.png_compression}")


@dataclass
class SimulateConfig:
    """Config of `mvba simulate` (configs/simulate/*.yaml)."""
    kind: Literal["sequence", "calibration"] = "sequence"   # flight or board calibration set
    seed: int = 0                        # every random choice derives from this
    frames: int = 100                    # number of frame sets
    rate_hz: float = 14.0                # frame-set rate (timestamps)
    rig: RigSpec = field(default_factory=RigSpec)
    world: WorldSpec = field(default_factory=WorldSpec)
    trajectory: TrajectorySpec = field(default_factory=TrajectorySpec)
    calibration: CalibrationSpec = field(default_factory=CalibrationSpec)
    render: RenderSpec = field(default_factory=RenderSpec)
    landmarks: LandmarkSpec = field(default_factory=LandmarkSpec)
    faults: FaultSpec = field(default_factory=FaultSpec)    # fault scenarios (docs/faults.md)
    gnss: GnssSpec = field(default_factory=GnssSpec)    # GNSS fixes (docs/georeferencing.md)

    def validate(self) -> None:
        if self.frames < 1:
            raise ConfigError(f"frames must be >= 1, found {self.frames}")
        if not self.rate_hz > 0:
            raise ConfigError(f"rate_hz must be positive, found {self.rate_hz}")
        for part in (self.rig, self.world, self.trajectory, self.calibration, self.render,
                     self.landmarks, self.faults, self.gnss):
            part.validate()
        if self.kind == "calibration" and self.trajectory.type != "static":
            raise ConfigError("a calibration set needs trajectory.type: static (the board "
                              "moves, the rig stands still)")
        if self.kind == "calibration" and self.faults.active:
            raise ConfigError("faults apply to sequences (kind: sequence), not to calibration "
                              "sets")


def config_text(config: SimulateConfig) -> str:
    """The resolved config as YAML (truth/simulate.yaml). Sections that are off (no faults, no
    rotate-in-place segments, no calibration room, no supersampling, no lens PSF) are left
    out, so that folders written before these options existed still count as up to date."""
    d = to_dict(config)
    if not config.faults.active:
        d.pop("faults", None)
    if not config.gnss.enabled:
        d.pop("gnss", None)
    if not config.trajectory.rotate_in_place:
        d["trajectory"].pop("rotate_in_place", None)
    if config.render.supersample == 1:              # one ray per pixel, as before the option
        d["render"].pop("supersample", None)
    if config.render.psf_sigma_px == 0:             # no lens PSF, as before the option
        d["render"].pop("psf_sigma_px", None)
    if not config.rig.calibration_sigma:            # no sigma written: its keys are unused
        for key in ("calibration_sigma", "sigma_focal_rel", "sigma_principal_point_px",
                    "sigma_rotation_deg", "sigma_translation_mm"):
            d["rig"].pop(key, None)
    if not config.calibration.room_boards:          # no calibration room: its keys are unused
        for key in ("room_boards", "room_target", "room_tilt_deg", "room_shift"):
            d["calibration"].pop(key, None)
    return yaml.safe_dump(d, sort_keys=False)


# ----------------------------------------------------------------------------- config files

def resolve_config_path(name: str | Path) -> Path:
    """A config path, or a preset name from configs/simulate/ (`uav4_paper`)."""
    p = Path(name)
    if p.is_file():
        return p
    cand = CONFIG_DIR / f"{name}.yaml"
    if p.suffix == "" and cand.is_file():
        return cand
    presets = sorted(q.stem for q in CONFIG_DIR.glob("*.yaml")) if CONFIG_DIR.is_dir() else []
    raise ConfigError(f"{name}: config file not found; pass a YAML file or one of the presets "
                      f"{', '.join(presets)}")


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_simulate_config(path: str | Path, extra: str | Path | None = None) -> SimulateConfig:
    """Load a simulate config (path or preset name); `extra` YAML keys override it."""
    p = resolve_config_path(path)
    data = read_yaml(p) or {}
    source = str(p)
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping at top level")
    if extra is not None:
        more = read_yaml(extra) or {}
        if not isinstance(more, dict):
            raise ConfigError(f"{extra}: expected a mapping at top level")
        data = _merge(data, more)
        source = f"{p} + {extra}"
    return load_config(SimulateConfig, data, source=source)


def resolve_target(name: str) -> tuple[dict, Path]:
    p = Path(name)
    if not p.is_file():
        cand = TARGET_DIR / f"{name}.yaml"
        if p.suffix == "" and cand.is_file():
            p = cand
        elif (REPO_ROOT / name).is_file():
            p = REPO_ROOT / name
        else:
            raise ConfigError(f"calibration.target: target file {name!r} not found (give a "
                              f"path or a name from {TARGET_DIR})")
    return load_target(p), p


# ----------------------------------------------------------------------------- the stage

def build_rig(cfg: SimulateConfig) -> Rig:
    if cfg.rig.file:
        rig = Rig.load(cfg.rig.file)
        if cfg.rig.width is not None:
            rig = scale_rig(rig, cfg.rig.width, cfg.rig.height)
    else:
        rig = rig_preset(cfg.rig.preset, cfg.rig.width, cfg.rig.height, cfg.rig.pixel_sigma)
    return with_calibration_sigma(rig, cfg.rig) if cfg.rig.calibration_sigma else rig


def with_calibration_sigma(rig: Rig, spec: RigSpec) -> Rig:
    """`rig` with a `sigma` block per camera from `spec` (focal relative, principal point px,
    cam_from_rig deg / mm; distortion / extra parameters: unknown)."""
    from mvba.rig import CalibrationSigma

    for c, rc in enumerate(rig.cameras):
        p = np.full(len(rc.camera.params), np.nan)
        p[0:2] = spec.sigma_focal_rel * np.abs(np.asarray(rc.camera.params[0:2], dtype=float))
        p[2:4] = spec.sigma_principal_point_px
        sig = CalibrationSigma(p, np.full(3, math.radians(spec.sigma_rotation_deg)),
                               np.full(3, spec.sigma_translation_mm * 1e-3))
        rig = rig.replace_camera(c, sigma=sig)
    return rig


def build_scene(cfg: SimulateConfig) -> tuple[Rig, Trajectory, World, dict | None]:
    """Rig, trajectory and world of a config (no rendering); target description if any."""
    rig = build_rig(cfg)
    traj = make_trajectory(cfg.trajectory, cfg.frames, cfg.rate_hz)
    target = None
    boards = []
    if cfg.kind == "calibration":
        target, _ = resolve_target(cfg.calibration.target)
        target = dict(target)
        target["margin"] = cfg.calibration.margin
        boards = [validate_target(target)]
        for extra in cfg.calibration.room_board_targets():
            boards.append(validate_target({**extra, "margin": cfg.calibration.margin}))
    world = build_world(cfg.world, cfg.seed, traj.path_xy, boards=boards)
    return rig, traj, world, target


def _tum_line(ts: float, R: np.ndarray, t: np.ndarray) -> str:
    w, x, y, z = matrix_to_quat(R)
    return (f"{ts:.6f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} "
            f"{x:.12f} {y:.12f} {z:.12f} {w:.12f}")


def _identity_progress(iterable, total=None, desc=""):
    return iterable


def simulate(config: SimulateConfig, out_dir: str | Path, overwrite: bool = False,
             progress: Callable | None = None) -> Path:
    """Render the sequence of `config` into `out_dir` (atomically); returns `out_dir`.

    `progress(iterable, total=, desc=)` wraps the frame loop (e.g. a tqdm factory). An existing
    folder written by the same config is left alone; another one needs `overwrite`.
    """
    if not isinstance(config, SimulateConfig):
        raise ConfigError("simulate() needs a SimulateConfig (see load_simulate_config)")
    config.validate()
    out_dir = Path(out_dir)
    progress = progress or _identity_progress
    cfg_text = config_text(config)
    marker = out_dir / "truth" / "simulate.yaml"
    if out_dir.exists() and not overwrite:
        if marker.is_file() and marker.read_text(encoding="utf-8") == cfg_text \
                and (out_dir / "groundtruth.txt").is_file():
            logger.info("%s is up to date (same config); nothing to do", out_dir)
            return out_dir
        from mvba.io.manifest import exists_error   # (issue 14: no --overwrite hint for a
        raise exists_error(out_dir, "sequence")     # folder mvba did not write)
    from mvba.io.atomic import check_writable

    check_writable(out_dir, overwrite=True, kind="sequence")   # before the scene is built
    sc = _scene(config)
    rend = config.render
    renderer = Renderer(sc.world, sc.rig, noise_sigma=rend.noise_sigma,
                        vignetting=rend.vignetting, supersample_edges=rend.supersample_edges,
                        anisotropy=rend.anisotropy, supersample=rend.supersample,
                        threads=rend.threads, seed=config.seed,
                        psf_sigma_px=rend.psf_sigma_px)
    blur_stats: dict = {}
    try:
        with atomic_dir(out_dir, overwrite=overwrite, kind="sequence") as tmp:
            _write_sequence_files(tmp, sc, config)
            if config.gnss.enabled:
                _write_gnss(tmp, sc, config)
            picker, corners = _render_frames(tmp, sc, config, renderer, progress, blur_stats)
            _write_landmarks(tmp / "truth", sc, renderer, picker)
            if sc.plan is not None:
                info = sc.plan.truth(sc.rig.names, [f"{f:06d}" for f in sc.kept])
                info["config"] = to_dict(config.faults)
                info["blur_px"] = {
                    "description": "per blurred frame set and camera: median, 95th percentile "
                                   "and max blur length (px) of the valid pixels",
                    "frames": blur_stats}
                atomic_write_text(tmp / "truth" / "faults.json", json.dumps(info, indent=1))
            if sc.calib:
                _write_board_truth(tmp / "truth", sc, *corners)
            atomic_write_text(tmp / "truth" / "README.md", _TRUTH_README)
            atomic_write_text(tmp / "truth" / "simulate.yaml", cfg_text)
    finally:
        renderer.close()
    return out_dir


@dataclass
class _Scene:
    """What `simulate` renders: the scene, the frame sets written and the boards' poses."""
    rig: Rig
    traj: Trajectory
    world: World
    target: dict | None
    plan: FaultPlan | None
    kept: np.ndarray                # (F',) frame sets written
    kept_index: np.ndarray          # (F,) index into kept, -1 for a dropped frame set
    missing: np.ndarray             # (F, C) bool: image not written
    calib: bool                     # a calibration set (boards posed per frame set)
    R_wb: np.ndarray | None = None  # (F, B, 3, 3) world_from_board per frame set
    t_wb: np.ndarray | None = None  # (F, B, 3)
    aimed: np.ndarray | None = None  # (F, 2) cameras each view was aimed at (-1: none)

    def posed(self, f: int) -> World:
        """The world of frame f (every board at its pose)."""
        if not self.calib:
            return self.world
        w = self.world
        for j in range(len(self.world.boards)):
            w = w.with_board_pose(j, self.R_wb[f, j], self.t_wb[f, j])
        return w


def _scene(config: SimulateConfig) -> _Scene:
    rig, traj, world, target = build_scene(config)
    F = len(traj)
    C = len(rig)
    calib = config.kind == "calibration"
    plan = (FaultPlan(config.faults, F, rig.names, config.rate_hz) if config.faults.active
            else None)
    kept = plan.kept if plan is not None else np.arange(F)       # frame sets written
    kept_index = np.full(F, -1, np.int64)
    kept_index[kept] = np.arange(len(kept))
    missing = plan.missing if plan is not None else np.zeros((F, C), bool)
    sc = _Scene(rig=rig, traj=traj, world=world, target=target, plan=plan, kept=kept,
                kept_index=kept_index, missing=missing, calib=calib)
    if calib and config.calibration.is_room:
        sc.R_wb, sc.t_wb = room_poses(world, rig, traj.R[0], traj.t[0], F, config.calibration,
                                      config.seed)                  # (F, B, 3, 3), (F, B, 3)
        sc.aimed = np.full((F, 2), -1, np.int64)
    elif calib:
        R_wb, t_wb, sc.aimed = board_poses(world, rig, traj.R[0], traj.t[0], F,
                                           config.calibration, config.seed)
        sc.R_wb, sc.t_wb = R_wb[:, None], t_wb[:, None]
    return sc


def _write_sequence_files(tmp: Path, sc: _Scene, config: SimulateConfig) -> None:
    """rig.yaml, the camera folders, timestamps.txt, groundtruth.txt and truth/ (rig.yaml,
    world.yaml, target files)."""
    rig, traj, world = sc.rig, sc.traj, sc.world
    truth = tmp / "truth"
    truth.mkdir()
    rig.save(tmp / "rig.yaml")
    rig.save(truth / "rig.yaml")         # the true rig, also kept beside the truth
    for rc in rig.cameras:
        (tmp / rc.name).mkdir()
    atomic_write_text(tmp / "timestamps.txt",
                      "".join(f"{traj.timestamps[f]:.6f}\n" for f in sc.kept))
    atomic_write_text(tmp / "groundtruth.txt", traj.tum_text() if len(sc.kept) == len(traj)
                      else _tum_subset(traj, sc.kept))
    desc = world.description()
    atomic_write_text(truth / "world.yaml",
                      "# scene description for mvba.synthetic.load_world (seed + boxes "
                      "+ spec); boards are posed per frame by board_poses.txt\n"
                      + yaml.safe_dump(desc, sort_keys=False, default_flow_style=None,
                                       width=100))
    if sc.calib:
        pub = {k: v for k, v in sc.target.items() if k not in ("margin", "px_per_square")}
        atomic_write_text(truth / "target.yaml", yaml.safe_dump(pub, sort_keys=False,
                                                                default_flow_style=None))
        for j, extra in enumerate(config.calibration.room_board_targets(), start=1):
            atomic_write_text(truth / f"target_board{j}.yaml",
                              yaml.safe_dump(extra, sort_keys=False, default_flow_style=None))


def _write_gnss(tmp: Path, sc: _Scene, config: SimulateConfig) -> None:
    """gnss.csv (the fixes, WGS84) and truth/gnss_truth.csv (true antenna positions in the
    world = ENU frame at `gnss.origin`, and which fixes are outliers)."""
    from mvba.synthetic.gnss import gnss_csv, simulate_gnss

    spec, ts = config.gnss, sc.traj.timestamps
    fixes = simulate_gnss(spec, sc.traj.world_from_rig_at, float(ts[0]), float(ts[-1]),
                          np.random.default_rng([config.seed, 18]))     # its own stream
    atomic_write_text(tmp / "gnss.csv", gnss_csv(spec, fixes))
    rows = [f"{t:.9f},{x:.6f},{y:.6f},{z:.6f},{int(o)}"
            for t, (x, y, z), o in zip(fixes.timestamps, fixes.enu_true, fixes.outlier)]
    atomic_write_text(tmp / "truth" / "gnss_truth.csv",
                      "# true antenna positions, world frame = ENU at gnss.origin (m)\n"
                      "timestamp,east,north,up,outlier\n" + "\n".join(rows) + "\n")


def _png_params(rend: RenderSpec) -> list[int]:
    png = [cv2.IMWRITE_PNG_COMPRESSION, int(rend.png_compression)]
    if rend.png_compression >= 6:       # smallest files: zlib 'filtered' strategy
        png += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_FILTERED]
    return png


def _render_frames(tmp: Path, sc: _Scene, config: SimulateConfig, renderer: Renderer,
                   progress: Callable, blur_stats: dict):
    """Render and write every kept frame set's images; pick the landmarks on the sampled
    frame sets; calibration sets: the true corner pixels. Returns (the LandmarkPicker,
    (corner pixels (F, C, K, 2), visible (F, C, K)) or None)."""
    rig, traj, world, plan = sc.rig, sc.traj, sc.world, sc.plan
    F, C, B = len(traj), len(rig), len(world.boards)
    sample = set(sc.kept[sample_frame_indices(len(sc.kept), config.landmarks)].tolist())
    picker = LandmarkPicker(config.landmarks, len(sample), C, FIRST_OBJECT + world.n_boxes)
    png = _png_params(config.render)
    corners = None
    if sc.calib:
        K = sum(len(b.corners) for b in world.boards)
        corners = (np.zeros((F, C, K, 2)), np.zeros((F, C, K), bool))
    for f in progress(range(F), total=F, desc="simulate"):
        if sc.kept_index[f] < 0:
            continue                      # frame set dropped by every camera
        R_wr, t_wr = traj.R[f], traj.t[f]
        w_f = sc.posed(f)
        want = f in sample
        rig_from_world = (R_wr.T, -R_wr.T @ t_wr)
        if plan is None:
            res = renderer.render(rig_from_world, frame=f, world=w_f, return_hits=want)
            images, hits = res if want else (res, None)
            clean = images
        else:
            vals, hits = renderer.render_radiance(rig_from_world, w_f)
            clean = renderer.finish(vals, f) if want else None
            vals = apply_faults(plan, f, vals, hits, renderer, traj, w_f, blur_stats)
            images = renderer.finish(vals, f)
        for c, (rc, img) in enumerate(zip(rig.cameras, images)):
            if sc.missing[f, c]:
                continue
            path = tmp / rc.name / f"{f:06d}.png"
            if not cv2.imwrite(str(path), img, png):
                raise OutputError(f"{path}: cannot write image")
        if want:
            poses = renderer.camera_poses(rig_from_world)
            for c, rc in enumerate(rig.cameras):
                picker.add(int(sc.kept_index[f]), c, rc.camera, clean[c], hits[c],
                           poses[c][0], poses[c][1], w_f)
        if sc.calib:
            truth_b = [corner_truth(w_f, rig, R_wr, t_wr, j) for j in range(B)]
            corners[0][f] = np.concatenate([p for p, _ in truth_b], axis=1)
            corners[1][f] = np.concatenate([v for _, v in truth_b], axis=1)
    return picker, corners


def _write_landmarks(truth: Path, sc: _Scene, renderer: Renderer, picker: LandmarkPicker
                     ) -> None:
    """truth/landmarks.npz: the picked landmarks and their visibility in every kept frame set."""
    lm = picker.result()
    vis = np.zeros((len(lm["X"]), len(sc.kept), len(sc.rig)), bool)
    for i, f in enumerate(sc.kept):
        R_wr, t_wr = sc.traj.R[f], sc.traj.t[f]
        w_f = sc.posed(f)
        poses = renderer.camera_poses((R_wr.T, -R_wr.T @ t_wr))
        for c, rc in enumerate(sc.rig.cameras):
            vis[:, i, c] = visibility(w_f, lm["X"], lm["surface_id"], rc.camera, *poses[c])
    np.savez_compressed(truth / "landmarks.npz", visible=vis, **lm)


def _write_board_truth(truth: Path, sc: _Scene, corner_px: np.ndarray,
                       corner_vis: np.ndarray) -> None:
    """Calibration sets: board_poses.txt (board<j>_poses.txt) and corners.npz."""
    traj, world = sc.traj, sc.world
    R_wb, t_wb = sc.R_wb, sc.t_wb
    B = len(world.boards)
    for j in range(B):
        lines = ["# timestamp tx ty tz qx qy qz qw  (world_from_board; board frame "
                 "= OpenCV object-point frame of the target)"]
        lines += [_tum_line(traj.timestamps[f], R_wb[f, j], t_wb[f, j])
                  for f in range(len(traj))]
        atomic_write_text(truth / ("board_poses.txt" if j == 0 else
                                   f"board{j}_poses.txt"), "\n".join(lines) + "\n")
    # board_from_rig per view and board (the rig is static, but keep it general)
    R_br = np.einsum("fbji,fjk->fbik", R_wb, traj.R)
    t_br = np.einsum("fbji,fbj->fbi", R_wb, traj.t[:, None] - t_wb)
    extra = {} if B == 1 else {
        "board": np.concatenate([np.full(len(b.corners), j)
                                 for j, b in enumerate(world.boards)]),
        "board_from_rig_R_all": R_br, "board_from_rig_t_all": t_br}
    np.savez_compressed(truth / "corners.npz",
                        object_points=np.concatenate([b.corners for b in world.boards]),
                        ids=np.concatenate([b.corner_ids for b in world.boards]),
                        pixels=corner_px, visible=corner_vis,
                        aimed_cameras=sc.aimed, board_from_rig_R=R_br[:, 0],
                        board_from_rig_t=t_br[:, 0],
                        camera_names=np.array(sc.rig.names), **extra)


def _tum_subset(traj: Trajectory, frames: np.ndarray) -> str:
    lines = ["# timestamp tx ty tz qx qy qz qw  (world_from_rig, metres, world z up)"]
    lines += [_tum_line(traj.timestamps[f], traj.R[f], traj.t[f]) for f in frames]
    return "\n".join(lines) + "\n"


def apply_faults(plan: FaultPlan, f: int, vals: list, hits: list, renderer: Renderer,
                  traj: Trajectory, world: World, blur_stats: dict) -> list:
    """Radiance of frame set f after motion blur, fog and dark cameras (in this order: the
    exposure integrates the fogged scene, a dark camera receives less of it)."""
    C = len(vals)
    if plan.blurred[f]:
        b = plan.spec.blur
        e = b.exposure / plan.rate_hz
        ts = traj.timestamps[f]
        R_ends, t_ends = traj.world_from_rig_at([ts - e / 2, ts + e / 2])
        ends = [renderer.camera_poses((R.T, -R.T @ t)) for R, t in zip(R_ends, t_ends)]
        stats = []
        if b.method == "render":
            Rs, tsub = traj.world_from_rig_at(plan.sub_times(f))
            acc = [np.zeros_like(v, dtype=np.float64) for v in vals]
            for R, t in zip(Rs, tsub):
                sub, _ = renderer.render_radiance((R.T, -R.T @ t), world)
                for c in range(C):
                    acc[c] += sub[c]
            new = [(a / len(Rs)).astype(np.float32) for a in acc]
            for c in range(C):
                L = blur_lengths_render(renderer.cams[c], renderer.rig.cameras[c].camera,
                                        hits[c], ends[0][c], ends[1][c])
                stats.append(L)
        else:
            def one(c):
                return blur_reproject(vals[c], renderer.cams[c], renderer.rig.cameras[c].camera,
                                      hits[c], ends[0][c], ends[1][c], b.samples)
            res = list(renderer.map(one, range(C)))
            new = [r[0] for r in res]
            stats = [r[1] for r in res]
        vals = new
        blur_stats[int(f)] = [[round(float(np.median(L)), 2),
                               round(float(np.percentile(L, 95)), 2),
                               round(float(L.max()), 2)] if L.size else [0.0, 0.0, 0.0]
                              for L in stats]
    if plan.fogged(f):
        vals = [apply_fog(v, h, float(plan.visibility[f]), float(plan.airlight[f]))
                for v, h in zip(vals, hits)]
    for c in range(C):
        if plan.dark_level[f, c] < 1:
            vals[c] = vals[c] * plan.dark_level[f, c]
    return vals


_TRUTH_README = """# Ground truth of a rendered mvba sequence

- `rig.yaml`: the true rig (same as `../rig.yaml`).
- `world.yaml`: seed and full scene description; `mvba.synthetic.load_world(seq_dir)` rebuilds
  the identical world (`world.cast(origins, dirs)` = what a ray sees).
- `faults.json` (sequences with a `faults:` section, docs/faults.md): the clock's frame count,
  the frame sets written (`frame_names`), `dropped_frame_sets` (by every camera: also absent from
  timestamps.txt and groundtruth.txt), `missing_images` per camera, `dark` frame sets per camera,
  `fog_visibility_m` per frame set, `blurred_frame_sets` and `blur_px` (median, 95th percentile,
  max blur length per camera). Frame numbers are clock numbers (= image file names); the frame
  axis of `landmarks.npz` runs over the frame sets written.
- `simulate.yaml`: the config that produced this folder (`mvba simulate truth/simulate.yaml OUT`
  reproduces it byte for byte).
- `landmarks.npz`: `X` (M,4) homogeneous world points (|X| = 1, Xh >= 0, Xh = 0 at infinity),
  `surface_id` (M,) (0 sky, 1 ground, 2 mountains, 3+ boxes), `visible` (M,F,C) bool,
  `first_frame`, `first_camera`, `first_pixel`; `mvba.synthetic.landmarks.observations` turns
  them into pixel/ray observations.
- calibration sets: `target.yaml` (target description), `board_poses.txt` (TUM, world_from_board),
  `corners.npz`: `object_points` (K,3) board frame, `ids` (K,), `pixels` (F,C,K,2) exact corner
  pixels (mvba convention, centre of the top-left pixel = (0,0)), `visible` (F,C,K),
  `aimed_cameras` (F,2), `board_from_rig_R` (F,3,3), `board_from_rig_t` (F,3), `camera_names`.
- calibration rooms (several boards, `calibration.room_boards`): also `target_board<j>.yaml` and
  `board<j>_poses.txt` per extra board j; in `corners.npz` the corners of all boards one after
  the other (board j's ids follow board j-1's), `board` (K,) their board index and
  `board_from_rig_R_all` (F,B,3,3), `board_from_rig_t_all` (F,B,3).
- `../groundtruth.txt`: TUM `timestamp tx ty tz qx qy qz qw` of world_from_rig per frame set.
"""


# ----------------------------------------------------------------------------- readers

def load_world(seq_dir: str | Path, frame: int | None = None) -> World:
    """Rebuild the World of a simulated sequence from `truth/world.yaml` (boards placed at
    `frame`'s pose when given)."""
    seq_dir = Path(seq_dir)
    p = seq_dir / "truth" / "world.yaml"
    if not p.is_file():
        raise InputError(f"{p}: not found; {seq_dir} is not a folder written by mvba simulate")
    world = World.from_description(read_yaml(p))
    if frame is not None and world.boards:
        poses = read_tum(seq_dir / "truth" / "board_poses.txt")
        if not 0 <= frame < len(poses[0]):
            raise InputError(f"frame {frame} out of range 0..{len(poses[0]) - 1}")
        world = world.with_board_pose(0, poses[1][frame], poses[2][frame])
    return world


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(timestamps (F,), R (F,3,3), t (F,3)) of a TUM file (`#` lines are comments)."""
    from mvba.geometry import quat_to_matrix

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: trajectory file not found")
    rows = []
    for i, line in enumerate(path.read_text(encoding="utf-8").splitlines()):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise InputError(f"{path}:{i + 1}: expected 8 numbers "
                             f"(timestamp tx ty tz qx qy qz qw), found {len(parts)}")
        rows.append([float(v) for v in parts])
    a = np.array(rows).reshape(-1, 8)
    q = np.column_stack([a[:, 7], a[:, 4:7]])
    return a[:, 0], quat_to_matrix(q), a[:, 1:4]


def load_landmarks(seq_dir: str | Path) -> dict:
    """The arrays of `truth/landmarks.npz` as a dict."""
    p = Path(seq_dir) / "truth" / "landmarks.npz"
    if not p.is_file():
        raise InputError(f"{p}: not found")
    with np.load(p) as z:
        return {k: z[k] for k in z.files}
