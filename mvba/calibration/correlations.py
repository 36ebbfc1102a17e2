"""Which correlated parameter pairs of a calibration are harmless, and the warning for the rest.

A pair within one camera's distortion coefficients, fx ~ fy, or between board poses is
harmless: the data fix their joint effect on the projection. A pair with the principal point,
a cam_from_rig or across cameras means weak geometry. `calibration_report.json` lists every
pair above `correlation_warning` ('correlations'); only the others are warned about (the
quality table of `mvba run` grades them the same way, `mvba.quality`).
"""
from __future__ import annotations

__all__ = ["correlation_kind", "correlation_warning"]

_DISTORTION = {"k1", "k2", "k3", "k4", "k5", "k6", "p1", "p2", "xi", "alpha"}


def correlation_kind(a: str, b: str) -> str:
    """Which of the harmless kinds a correlated parameter pair (names like 'cam3.k3',
    'cam0.cam_from_rig.rx', 'board1.board0_from_board.tx') is, or 'structural'."""
    ca, pa = a.split(".", 1)
    cb, pb = b.split(".", 1)
    if ca.startswith("board") and cb.startswith("board"):
        return "board poses"
    if ca == cb and pa in _DISTORTION and pb in _DISTORTION:
        return "one camera's distortion"
    if ca == cb and {pa, pb} == {"fx", "fy"}:
        return "fx ~ fy"
    return "structural"


def correlation_warning(pairs: list[dict], threshold: float) -> str | None:
    """The warning for the correlated pairs (dicts with 'a', 'b', 'rho', strongest first) that
    are not of a harmless kind, or None when all are harmless (or there are none)."""
    weak = [p for p in pairs if correlation_kind(p["a"], p["b"]) == "structural"]
    if not weak:
        return None
    harmless = len(pairs) - len(weak)
    return (f"{len(weak)} parameter pairs correlate with |rho| > {threshold:g} beyond the "
            f"harmless kinds (strongest: {weak[0]['a']} ~ {weak[0]['b']}, rho = "
            f"{weak[0]['rho']:.3f}; {harmless} more within one camera's distortion, fx ~ fy "
            "or board poses): weak geometry, take more and more varied views; see "
            "'correlations'")
