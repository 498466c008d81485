"""Evaluation: the paper's MSE, NMSE and Pearson r; frame-wise baselines; evaluation runs."""

from .baselines import BASELINES, GmmRegression, NeutralFace, RidgeRegression
from .evaluate import evaluate_baselines, evaluate_hmm, evaluate_predictions
from .metrics import mse, nmse, paper_mse, pearson, pooled, score

__all__ = [
    "BASELINES",
    "GmmRegression",
    "NeutralFace",
    "RidgeRegression",
    "evaluate_baselines",
    "evaluate_hmm",
    "evaluate_predictions",
    "mse",
    "nmse",
    "paper_mse",
    "pearson",
    "pooled",
    "score",
]
