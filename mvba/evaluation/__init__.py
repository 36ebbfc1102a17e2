"""Evaluation: trajectory alignment (Umeyama SE3/Sim3), ATE/RPE, incremental-vs-batch
deviations, pycolmap's reference reconstruction, plots, and synthetic models with known truth.

Heavy modules (`reference`, `plots`, `synthetic_model`) are imported on use, not here.
"""
from mvba.evaluation.alignment import Similarity, align_positions, umeyama
from mvba.evaluation.metrics import (GON_PER_RAD, ate, centres, deviations, position_sigma, rpe,
                                     summarize)

__all__ = ["Similarity", "align_positions", "umeyama", "GON_PER_RAD", "ate", "centres",
           "deviations", "position_sigma", "rpe", "summarize"]
