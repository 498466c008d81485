"""Accuracy of synthesised FAPs against the truth.

- ``paper_mse``: the paper's section-6 formula, sum_t sum_j (truth - synth)^2 / (T * NOFAP),
  "x 100 %".  With FAPs in FAPU the raw value is in FAPU^2; the paper's figures (0.2-9) are
  consistent with FAPs expressed as fractions of MNS0 (FAPU / 1024) and the result in percent,
  so ``paper_mse`` = 100 * mean(((truth - synth) / 1024) ** 2).  ``mse`` is the raw FAPU^2.
- ``nmse``: per FAP, MSE divided by the variance of the truth (1 = no better than its mean;
  the neutral face scores mean(truth^2)/var(truth) >= 1).
- ``pearson``: per FAP correlation over time (0 for a constant track).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import InputError


def _check(truth: np.ndarray, synth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    truth = np.asarray(truth, dtype=float)
    synth = np.asarray(synth, dtype=float)
    if truth.shape != synth.shape or truth.ndim != 2:
        raise InputError(f"truth and synthesis must be equal (T, n_faps) arrays, got {truth.shape} and {synth.shape}")
    if len(truth) == 0:
        raise InputError("no frames to evaluate")
    return truth, synth


def paper_mse(truth: np.ndarray, synth: np.ndarray) -> float:
    truth, synth = _check(truth, synth)
    return float(100.0 * np.mean(((truth - synth) / 1024.0) ** 2))


def mse(truth: np.ndarray, synth: np.ndarray) -> np.ndarray:
    truth, synth = _check(truth, synth)
    return np.mean((truth - synth) ** 2, axis=0)


def nmse(truth: np.ndarray, synth: np.ndarray) -> np.ndarray:
    truth, synth = _check(truth, synth)
    var = truth.var(axis=0)
    return np.mean((truth - synth) ** 2, axis=0) / np.maximum(var, 1e-12)


def pearson(truth: np.ndarray, synth: np.ndarray) -> np.ndarray:
    truth, synth = _check(truth, synth)
    t = truth - truth.mean(axis=0)
    s = synth - synth.mean(axis=0)
    denom = np.sqrt((t**2).sum(axis=0) * (s**2).sum(axis=0))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (t * s).sum(axis=0) / denom
    return np.where(denom > 1e-12, r, 0.0)


def score(truth: np.ndarray, synth: np.ndarray, fap_ids: Sequence[int]) -> dict:
    """All metrics of one utterance as a JSON-ready dict."""
    per_fap_nmse = nmse(truth, synth)
    per_fap_r = pearson(truth, synth)
    per_fap_mse = mse(truth, synth)
    return {
        "frames": int(len(truth)),
        "paper_mse": paper_mse(truth, synth),
        "mse": float(per_fap_mse.mean()),
        "nmse": float(per_fap_nmse.mean()),
        "r": float(per_fap_r.mean()),
        "per_fap": {
            str(i): {"mse": float(m), "nmse": float(n), "r": float(r)}
            for i, m, n, r in zip(fap_ids, per_fap_mse, per_fap_nmse, per_fap_r)
        },
    }


def pooled(truths: Sequence[np.ndarray], synths: Sequence[np.ndarray], fap_ids: Sequence[int]) -> dict:
    """Metrics over all frames of several utterances together."""
    return score(np.vstack(truths), np.vstack(synths), fap_ids)
