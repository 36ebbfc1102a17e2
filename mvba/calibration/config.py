"""Configuration of `mvba calibrate` (defaults: configs/calibrate.yaml; CLI options override)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional

from mvba.errors import ConfigError

MODELS = ("OPENCV_FISHEYE", "EUCM", "PINHOLE", "OPENCV")


@dataclass
class CalibrationConfig:
    """Rig calibration from images of a planar board."""
    model: str = "OPENCV_FISHEYE"              # camera model of every camera (COLMAP name)
    camera_models: dict = field(default_factory=dict)  # per-camera overrides {cam2: EUCM}
    # camera folders of IMAGES_DIR to calibrate, in rig order ([]: every sub-folder with images)
    cameras: list[str] = field(default_factory=list)
    reference_camera: Optional[str] = None     # camera whose frame is the rig frame (None: first)
    fix_params: list[str] = field(default_factory=list)  # held constant: "k4" or "cam1.k4"
    pixel_sigma: float = 0.3                   # prior std of a detected corner (px); weights rays
    rig_pixel_sigma: float = 0.5               # pixel_sigma written to rig.yaml (tracking noise)
    min_corners: int = 8                       # views with fewer detected corners are not used
    subpix_half_window: int = 5                # cornerSubPix half window (px), shrunk near the rim
    chessboard_fallback: Literal["sb", "sb_exhaustive", "none"] = "sb"  # if classic fails
    workers: int = 0                           # detection threads (0: one per core)
    weighting: Literal["covariance", "isotropic"] = "covariance"  # ray residual weight (docs)
    loss: Literal["huber", "cauchy", "none"] = "huber"   # robust kernel of the adjustment
    loss_scale: float = 3.0                    # kernel width in robust std of the residuals
    # covariance of the result: "sandwich" (per-corner heteroscedasticity-consistent, from the
    # residuals) or "white" (variance factor x (J^T W J)^-1: one noise level for every corner)
    covariance: Literal["sandwich", "white"] = "sandwich"
    outlier_view_factor: float = 4.0           # reject views with RMS > factor x median RMS ...
    outlier_view_min_px: float = 1.0           # ... and above this many pixels
    outlier_corner_factor: float = 5.0         # drop corners with error > factor x robust std
    outlier_corner_min_px: float = 0.3         # ... and above this many pixels
    max_rejection_rounds: int = 3              # adjust / reject views rounds
    max_iterations: int = 100                  # Levenberg-Marquardt iterations per adjustment
    tolerance: float = 1e-10                   # relative cost decrease that ends an adjustment
    correlation_warning: float = 0.95          # warn for parameter pairs with |rho| above this
    max_ray_angle_deg: Optional[float] = None  # FOV written to rig.yaml (None: see docs)
    plots: bool = True                         # write the PNG plots next to rig.yaml
    extra_targets: list[str] = field(default_factory=list)  # calibration room: target files
    #   of the boards besides --target (chessboards told apart by their corner counts, or
    #   ChArUco boards with disjoint marker ids; the boards must stand still relative to each
    #   other), docs/calibration.md

    def validate(self) -> None:
        for name, m in [("model", self.model), *[(f"camera_models.{k}", v)
                                                  for k, v in self.camera_models.items()]]:
            if m not in MODELS:
                raise ConfigError(f"'{name}' must be one of {', '.join(MODELS)}, found {m!r}")
        for k in self.camera_models:
            if not isinstance(k, str):
                raise ConfigError(f"'camera_models' keys must be camera names, found {k!r}")
        if self.pixel_sigma <= 0 or self.rig_pixel_sigma <= 0:
            raise ConfigError("'pixel_sigma' and 'rig_pixel_sigma' must be positive")
        if self.min_corners < 4:
            raise ConfigError(f"'min_corners' must be at least 4, found {self.min_corners}")
        if self.loss_scale <= 0 or self.outlier_view_factor <= 1 \
                or self.outlier_corner_factor <= 1:
            raise ConfigError("'loss_scale' must be positive, 'outlier_view_factor' and "
                              "'outlier_corner_factor' above 1")
        if self.max_ray_angle_deg is not None and not 0 < self.max_ray_angle_deg <= 180:
            raise ConfigError(f"'max_ray_angle_deg' must be in (0, 180], "
                              f"found {self.max_ray_angle_deg}")
        if not all(isinstance(p, str) and p for p in self.extra_targets):
            raise ConfigError("'extra_targets' must be a list of target file paths")
        if self.covariance not in ("sandwich", "white"):
            raise ConfigError(f"'covariance' must be 'sandwich' or 'white', found "
                              f"{self.covariance!r}")
        if not 0 < self.correlation_warning < 1:
            raise ConfigError("'correlation_warning' must lie in (0, 1)")

    def model_of(self, camera: str) -> str:
        return self.camera_models.get(camera, self.model)
