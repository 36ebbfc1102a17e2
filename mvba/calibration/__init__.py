"""Rig calibration from images of a planar board (`mvba calibrate`).

    from mvba.calibration import CalibrationConfig, calibrate
    paths = calibrate(CalibrationConfig(model="OPENCV_FISHEYE"), "calib_images/",
                      "configs/targets/chessboard.yaml", "out/rig.yaml")

Modules: `target` (board descriptions), `detect` (image sets, OpenCV corner detection),
`intrinsics` (initial intrinsics per model), `poses` (ray-based resection, rotation averaging,
initial rig), `bundle` (the calibrating bundle adjustment in ray space, covariance), `pipeline`
(detections -> calibrated rig), `report` (report JSON and plots), `stage` (the stage function),
`synthetic` (board observations with ground truth for tests and benchmarks).
"""
from mvba.calibration.config import CalibrationConfig
from mvba.calibration.target import Target, load_target

__all__ = ["CalibrationConfig", "Target", "calibrate", "load_target"]


def __getattr__(name):
    if name == "calibrate":
        from mvba.calibration.stage import calibrate

        return calibrate
    raise AttributeError(name)
