"""Configuration of `mvba track` (loaded by `mvba.config.load_config`; unknown keys rejected).

Defaults are tuned for 752x480 fisheye images of a 4-camera rig at 20-30 Hz; configs/track.yaml
lists every field with the same defaults. docs/tracking.md explains the choices.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from mvba.errors import ConfigError


@dataclass
class DetectConfig:
    """Shi-Tomasi detection with bucketing inside the camera's valid field of view."""
    grid: tuple[int, int] = (12, 8)           # buckets across x down (cells span the whole image)
    # feature cap per bucket (spreads features over the circle)
    max_per_cell: int = 3
    # feature budget per camera, bounds the cost per frame on dense texture (0 = one per 1000 image
    # pixels, at least 1.25 x grid cells x max_per_cell: 360 for 752x480)
    max_features: int = 0
    # goodFeaturesToTrack quality, relative to the image's best corner
    quality_level: float = 0.002
    min_distance_px: float = 8.0              # minimum distance between features (new and existing)
    block_size: int = 5                       # Shi-Tomasi structure-tensor window (px)
    mask_erosion_px: int = 8                  # features stay this far inside the valid-FOV mask
    # ... and inside the image area that was ever brighter than this grey level (a lens' black
    # border; 0 = off)
    border_level: float = 12.0
    redetect_every: int = 4                   # detect in empty buckets at least every N frames
    # ... or when the feature count fell below this fraction of the last count after detection
    redetect_below: float = 0.85

    def validate(self) -> None:
        if self.grid[0] < 1 or self.grid[1] < 1:
            raise ConfigError(f"'detect.grid' must be two positive integers, found {self.grid}")
        if self.max_per_cell < 1:
            raise ConfigError("'detect.max_per_cell' must be >= 1")
        if not 0 < self.quality_level < 1:
            raise ConfigError("'detect.quality_level' must be in (0, 1)")
        if self.block_size < 3 or self.block_size % 2 == 0:
            raise ConfigError("'detect.block_size' must be an odd integer >= 3")
        if self.max_features < 0:
            raise ConfigError(f"'detect.max_features' must be >= 0 (0 = from the image size), "
                              f"found {self.max_features}")
        if self.redetect_every < 1:
            raise ConfigError("'detect.redetect_every' must be >= 1")


@dataclass
class KLTConfig:
    """Pyramidal Lucas-Kanade with a forward-backward check."""
    window_px: int = 11                       # LK window side (odd, px)
    levels: int = 3                           # pyramid levels above the base image
    max_iterations: int = 10                  # LK iterations per level
    epsilon: float = 0.02                     # LK stop when the update is below this (px)
    # LK drops points whose gradient matrix is weaker (cv2 minEigThreshold)
    min_eigenvalue: float = 1e-4
    fb_threshold_px: float = 0.5              # forward-backward error above which a track ends (px)
    # affine refinement against the feature's first patch: template side (odd px; 0 = off)
    template_px: int = 11
    # inverse-compositional Gauss-Newton iterations per refinement
    template_iterations: int = 2
    # refine (and test) against the template every N frames (between: KLT only; no drift builds up)
    template_every: int = 2
    # Gaussian weighting of the template around the feature (px; 0 = uniform)
    template_sigma_px: float = 0.0
    # the template's warp: "affine" in pixels, "tangent_affine" (affine in the tangent plane of
    # the feature's ray, through the camera model: the lens' second-order terms taken out, the
    # same six parameters; 40-frame fault_clean seeds 0-7 Ceres scale error RMS 0.245 -> 0.140
    # %, the 240-frame perturbed pair mixed; +50-70 % tracker CPU), or
    # "homography" in that plane (exact for a locally planar patch with any lens: no
    # second-order bias on planar ground, but noisier tracks on the rendered flights;
    # docs/tracking.md, "Blur-matched templates and the tangent-plane warp" and "The forward
    # cameras' radial bias")
    template_warp: str = "affine"
    # resolution-matched templates: before each refinement the template (kept as its raw first
    # patch) or the current image is blurred until both have the same blur at the warp's scale
    # (bilinear sampling and a receding feature blur the current patch; docs/tracking.md)
    blur_match: bool = True
    # the images' own blur (Gaussian sigma of lens and pixel, px) for `blur_match`, or "rig":
    # the median of the cameras' `image_blur_px` that `mvba calibrate` measured on its boards
    image_blur_px: float | str = 0.7
    # a track whose patch no longer matches its template (NCC) ends
    template_min_ncc: float = 0.8
    # ... or whose refinement moves it further from the KLT result
    template_max_shift_px: float = 1.5
    # the template is re-taken when its affine scale leaves [1/s, s]
    reanchor_scale: float = 1.6
    # a track ends when a template quadrant alone would move this far (patch across an occluding
    # edge; 0 = off)
    split_threshold_px: float = 0.35
    # a track ends when its template NCC falls this far below the best it had since the
    # template was taken (a patch sliding along an occluding edge; 0 = off) ...
    ncc_drop_max: float = 0.03
    # ... while a template quadrant alone would move more than this (px)
    ncc_drop_split_px: float = 0.2
    # a track ended by the template tests also loses its observations of the last N frames (<=
    # outliers.long_gap)
    drop_back_frames: int = 16
    # missing/dark frames a camera may skip and keep its tracks
    max_gap_frames: int = 2

    def validate(self) -> None:
        if self.window_px < 5 or self.window_px % 2 == 0:
            raise ConfigError("'klt.window_px' must be an odd integer >= 5")
        if not 0 <= self.levels <= 6:
            raise ConfigError("'klt.levels' must be in 0..6")
        if self.fb_threshold_px <= 0:
            raise ConfigError("'klt.fb_threshold_px' must be positive")
        if self.max_gap_frames < 0:
            raise ConfigError("'klt.max_gap_frames' must be >= 0")
        if self.template_px != 0 and (self.template_px < 5 or self.template_px % 2 == 0):
            raise ConfigError("'klt.template_px' must be 0 (off) or an odd integer >= 5")
        if self.template_warp not in ("affine", "tangent_affine", "homography"):
            raise ConfigError(f"'klt.template_warp' must be 'affine', 'tangent_affine' or "
                              f"'homography', found {self.template_warp!r}")
        if isinstance(self.image_blur_px, str):
            if self.image_blur_px != "rig":
                raise ConfigError(f"'klt.image_blur_px' must be a number of px in [0, 3] or "
                                  f"'rig', found {self.image_blur_px!r}")
        elif not 0.0 <= self.image_blur_px <= 3.0:
            raise ConfigError(f"'klt.image_blur_px' must be in [0, 3] px, found "
                              f"{self.image_blur_px}")
        if self.reanchor_scale <= 1.0:
            raise ConfigError("'klt.reanchor_scale' must be > 1")
        if not 0.0 <= self.ncc_drop_max < 2.0:
            raise ConfigError("'klt.ncc_drop_max' must be in [0, 2) (0 = off)")


@dataclass
class OutlierConfig:
    """Per-camera robust two-view check on rays between frame t and frame t - frame_gap."""
    enabled: bool = True                      # run the check (off: keep every KLT track)
    frame_gap: int = 4                        # short check: reference frame t - frame_gap ...
    short_every: int = 2                      # ... on every N-th frame that has no long check
    # long check (catches slowly sliding tracks, e.g. on occlusion edges): reference t - long_gap
    long_gap: int = 16
    # ... run every N frames; observations are final only after long_gap frames
    long_every: int = 4
    # long check also with frame t - long_gap/2: one static point must explain all three rays
    three_view: bool = True
    # largest residual of the three-ray triangulation (px units)
    three_view_threshold_px: float = 2.0
    # MSAC inlier threshold (Sampson angle on the sphere, in pixel units of the ray sigma)
    threshold_px: float = 1.5
    # threshold when the baseline is too small for E (rotation-only model)
    rotation_threshold_px: float = 4.0
    # below this 80th-percentile parallax the motion counts as pure rotation
    min_parallax_px: float = 1.5
    min_tracks: int = 12                      # fewer common tracks: skip the check this frame
    # a best model explaining fewer tracks is not trusted (no rejection)
    min_inlier_ratio: float = 0.5
    max_hypotheses: int = 256                 # MSAC hypothesis budget (drawn in vectorised batches)
    # hypotheses scored per batch (early stop by the RANSAC bound)
    batch: int = 32
    confidence: float = 0.999                 # RANSAC termination confidence

    def validate(self) -> None:
        if self.frame_gap < 1:
            raise ConfigError("'outliers.frame_gap' must be >= 1")
        if self.long_gap < self.frame_gap or self.long_every < 1 or self.short_every < 1:
            raise ConfigError("'outliers.long_gap' must be >= frame_gap, long_every and "
                              "short_every >= 1")
        if self.threshold_px <= 0 or self.rotation_threshold_px <= 0:
            raise ConfigError("'outliers' thresholds must be positive")
        if self.min_tracks < 8:
            raise ConfigError("'outliers.min_tracks' must be >= 8 (the 8-point model)")
        if not 0 < self.confidence < 1:
            raise ConfigError("'outliers.confidence' must be in (0, 1)")


@dataclass
class AssociationConfig:
    """Cross-camera association along the epipolar curve of each stereo pair."""
    enabled: bool = True                      # associate features between the rig's stereo pairs
    # nearest point searched (the curve runs from here to infinity)
    min_depth_m: float = 0.5
    # spacing of NCC samples along the curve (px, partner image)
    sample_step_px: float = 1.0
    max_samples: int = 640                    # cap on samples per curve
    # NCC patch side (odd, px), warped by the local ray-to-ray map
    patch_px: int = 7
    # template side of the affine sub-pixel refinement (odd, px)
    refine_px: int = 11
    # minimum normalised cross-correlation of the best sample
    ncc_threshold: float = 0.85
    # (1 - best) <= uniqueness * (1 - second best away from the peak)
    uniqueness: float = 0.6
    peak_exclusion_px: float = 3.0            # samples this close to the best are not 'second best'
    # left-right check: the back-search must land this close to the start
    lr_threshold_px: float = 1.5
    # a match this close to a partner feature joins that feature
    merge_radius_px: float = 2.0
    # patch standard deviation (grey levels) below which no search is made
    min_texture: float = 4.0
    # associated pairs drifting off the calibrated epipolar curve are split
    epipolar_threshold_px: float = 2.0
    # unassociated older features are searched again after N frames (on detection frames)
    retry_every: int = 10
    max_per_pair: int = 150                   # search budget per pair and direction per frame
    # an association is searched again this many frames later (0: never): the older feature's
    # match along its curve farther than verify_threshold_px from its partner cuts the pair
    verify_after: int = 2
    # cut an association when the later search lands this far from the partner (px)
    verify_threshold_px: float = 1.0
    # ... and drop it when one of its features ended before it could be checked (and at the
    # end of the sequence), unless it was made on a camera's first image (the start of the
    # sequence or after a gap: nothing earlier to track from, and the map starts there)
    drop_unverified: bool = True
    # a track ended as sliding (its recent observations dropped) also ends a stereo partner
    # associated after the frame the drop goes back to (and drops all the partner's rows)
    drop_slid_partners: bool = False

    def validate(self) -> None:
        if self.min_depth_m <= 0:
            raise ConfigError("'association.min_depth_m' must be positive")
        if self.patch_px < 3 or self.patch_px % 2 == 0:
            raise ConfigError("'association.patch_px' must be an odd integer >= 3")
        if self.refine_px < 5 or self.refine_px % 2 == 0:
            raise ConfigError("'association.refine_px' must be an odd integer >= 5")
        if not 0 < self.ncc_threshold < 1:
            raise ConfigError("'association.ncc_threshold' must be in (0, 1)")
        if not 0 < self.uniqueness <= 1:
            raise ConfigError("'association.uniqueness' must be in (0, 1]")
        if self.sample_step_px <= 0 or self.max_samples < 8:
            raise ConfigError("'association.sample_step_px' must be > 0 and max_samples >= 8")
        if self.retry_every < 1:
            raise ConfigError("'association.retry_every' must be >= 1")
        if self.verify_after < 0:
            raise ConfigError("'association.verify_after' must be >= 0 (frames; 0: off)")
        if self.verify_threshold_px <= 0:
            raise ConfigError("'association.verify_threshold_px' must be positive")


@dataclass
class TrackConfig:
    """Everything `mvba track` does; one section per step."""
    detect: DetectConfig = field(default_factory=DetectConfig)            # detection and bucketing
    klt: KLTConfig = field(default_factory=KLTConfig)                     # frame-to-frame tracking
    outliers: OutlierConfig = field(default_factory=OutlierConfig)        # ray-based MSAC rejection
    association: AssociationConfig = field(default_factory=AssociationConfig)  # stereo association
    # an image whose valid area has a lower mean grey level is 'dark'
    dark_mean: float = 10.0
    # ... or a lower standard deviation ('textureless'); its tracks pause
    dark_std: float = 3.0
    # Hz for timestamps when the sequence has no timestamps.txt (videos use their own rate)
    frame_rate: float = 20.0
    # cameras with different frame names: error (False) or gaps in frame_status (True)
    allow_missing_frames: bool = False
    # a ROS bag as the sequence: camera -> image topic (default: the one topic naming the camera)
    bag_topics: dict[str, str] = field(default_factory=dict)
    # seconds between header stamps of one frame set (null: a quarter of the median frame period)
    bag_sync_tolerance: float | None = None
    # frame sets between checkpoints of the resumable partial output
    checkpoint_every: int = 200
    preview_every: int = 10                   # with --preview: one picture every N frame sets
    # worker processes, each tracking whole stereo pairs (rig split at pairs; 1 = all in this
    # process; same result)
    processes: int = 2
    # worker threads for per-camera work in this process (with processes: 1 or a rig that does not
    # split)
    threads: int = 2
    seed: int = 0                             # seed of every random choice (MSAC samples)

    def validate(self) -> None:
        if self.checkpoint_every < 1 or self.preview_every < 1:
            raise ConfigError("'checkpoint_every' and 'preview_every' must be >= 1")
        if self.threads < 1:
            raise ConfigError("'threads' must be >= 1")
        if self.processes < 1:
            raise ConfigError(f"'processes' must be >= 1, found {self.processes}")
        if self.association.verify_after >= self.outliers.long_gap:
            raise ConfigError(
                f"'association.verify_after' ({self.association.verify_after}) must be below "
                f"'outliers.long_gap' ({self.outliers.long_gap}): a cut association drops the "
                "partner's observations since the association, which must still be in the "
                "look-back window")
        if self.frame_rate <= 0:
            raise ConfigError("'frame_rate' must be positive")
        if self.bag_sync_tolerance is not None and self.bag_sync_tolerance <= 0:
            raise ConfigError("'bag_sync_tolerance' must be positive (seconds) or null")
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in self.bag_topics.items()):
            raise ConfigError("'bag_topics' must map camera names to topic names")


def resolve_image_blur(cfg: TrackConfig, rig) -> TrackConfig:
    """`cfg` with `klt.image_blur_px: rig` replaced by the median of the rig's cameras'
    `image_blur_px` (`ConfigError` if a camera has none); a number is returned unchanged."""
    import dataclasses
    import statistics

    if not isinstance(cfg.klt.image_blur_px, str):
        return cfg
    missing = [c.name for c in rig.cameras if c.image_blur_px is None]
    if missing:
        raise ConfigError(f"'klt.image_blur_px: rig' needs the image_blur_px that mvba "
                          f"calibrate writes for every camera of the rig; not measured for "
                          f"{', '.join(missing)}: recalibrate, or give the blur in px (e.g. 0.7)")
    blur = float(statistics.median(c.image_blur_px for c in rig.cameras))
    return dataclasses.replace(cfg, klt=dataclasses.replace(cfg.klt, image_blur_px=blur))


def defaults_yaml() -> str:
    """configs/track.yaml: every field with its default and its comment from this module.

    Regenerate with `python -m mvba.tracking.config > configs/track.yaml`.
    """
    import dataclasses
    import re
    from pathlib import Path

    src = Path(__file__).read_text(encoding="utf-8").splitlines()
    comments: dict[tuple[str, str], str] = {}
    cls, above = None, []           # a field's comment: at the end of its line or above it
    for line in src:
        m = re.match(r"class (\w+)", line)
        if m:
            cls = m.group(1)
        c = re.match(r"    # (.*)$", line)
        if c:
            above.append(c.group(1))
            continue
        m = re.match(r"    (\w+): [^=]+= .*?#\s*(.*)$", line)
        f = re.match(r"    (\w+): [^=]+= ", line)
        if m and cls:
            comments[(cls, m.group(1))] = m.group(2)
        elif f and cls and above:
            comments[(cls, f.group(1))] = " ".join(above)
        above = []

    def fmt(v) -> str:
        if v is None:
            return "null"
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return repr(v) if not isinstance(v, str) else v

    out = ["# mvba track: every setting with its default (generated by "
           "`python -m mvba.tracking.config`",
           "# from mvba/tracking/config.py; docs/tracking.md explains them). Copy, edit, pass "
           "with --config;", "# unknown keys are an error."]
    cfg = TrackConfig()
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out.append(f"{f.name}:  # {comments[('TrackConfig', f.name)]}")
            for g in dataclasses.fields(v):
                out.append(f"  {g.name}: {fmt(getattr(v, g.name))}  "
                           f"# {comments[(type(v).__name__, g.name)]}")
        else:
            out.append(f"{f.name}: {fmt(v)}  # {comments[('TrackConfig', f.name)]}")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    print(defaults_yaml(), end="")
