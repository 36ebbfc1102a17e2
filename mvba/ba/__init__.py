"""Bundle adjustment: the ray bundle adjuster (incremental iSAM2-style and batch) of mvba.

`RayBundleAdjuster` (solver.py) is the incremental/batch solver on ray factors with homogeneous
points; docs/incremental_ba.md describes the design and the measurements behind it. The
COLMAP/Ceres calibrating batch adjustment lives in `mvba.ba.colmap*` (separate module).
"""
from mvba.ba.solver import BatchStats, RayBundleAdjuster, SolverOptions, UpdateStats

__all__ = ["BatchStats", "RayBundleAdjuster", "SolverOptions", "UpdateStats"]
