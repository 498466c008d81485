"""Seeded k-means (k-means++ seeding, Lloyd iterations) for initialising the emission model.

The paper (section 4) initialises B by k-means with k = N.  Empty clusters are re-seeded with the
point farthest from its centre, so every cluster ends with at least one member when
``n_points >= k``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["kmeans"]


def _sq_dist(X: np.ndarray, centers: np.ndarray) -> np.ndarray:
    d = (X**2).sum(axis=1)[:, None] - 2.0 * X @ centers.T + (centers**2).sum(axis=1)[None, :]
    np.maximum(d, 0.0, out=d)
    return d


def kmeans(
    X: np.ndarray,
    k: int,
    *,
    rng: np.random.Generator,
    n_iter: int = 100,
    tol: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """Cluster frames into ``k`` groups.

    Parameters
    ----------
    X : np.ndarray [shape=(T, D)]
    k : int
        ``1 <= k <= T``.
    rng : np.random.Generator
    n_iter : int
        Maximum number of Lloyd iterations.
    tol : float
        Stop when centres move less than ``tol`` times the data's total variance.

    Returns
    -------
    centers : np.ndarray [shape=(k, D)]
    labels : np.ndarray [shape=(T,)], int64
    """
    X = np.asarray(X, dtype=np.float64)
    T = X.shape[0]
    # k-means++ seeding
    centers = np.empty((k, X.shape[1]))
    centers[0] = X[rng.integers(T)]
    closest = _sq_dist(X, centers[:1])[:, 0]
    for c in range(1, k):
        total = closest.sum()
        if total <= 0.0:
            idx = rng.integers(T)
        else:
            idx = int(np.searchsorted(np.cumsum(closest), rng.random() * total))
            idx = min(idx, T - 1)
        centers[c] = X[idx]
        np.minimum(closest, _sq_dist(X, centers[c : c + 1])[:, 0], out=closest)
    scale = max(float(X.var(axis=0).sum()), 1e-300)
    labels = np.zeros(T, dtype=np.int64)
    for _ in range(n_iter):
        d = _sq_dist(X, centers)
        labels = d.argmin(axis=1)
        counts = np.bincount(labels, minlength=k)
        new = np.zeros_like(centers)
        np.add.at(new, labels, X)
        empty = counts == 0
        new[~empty] /= counts[~empty, None]
        if empty.any():
            point_d = d[np.arange(T), labels]
            order = np.argsort(point_d)[::-1]
            for c, idx in zip(np.flatnonzero(empty), order):
                new[c] = X[idx]
                labels[idx] = c
        shift = float(((new - centers) ** 2).sum())
        centers = new
        if shift <= tol * scale:
            break
    labels = _sq_dist(X, centers).argmin(axis=1)
    # guarantee non-empty clusters after the final assignment too
    counts = np.bincount(labels, minlength=k)
    if (counts == 0).any() and T >= k:
        d = _sq_dist(X, centers)
        taken = set()
        for c in np.flatnonzero(counts == 0):
            order = np.argsort(d[np.arange(T), labels])[::-1]
            for idx in order:
                if counts[labels[idx]] > 1 and idx not in taken:
                    counts[labels[idx]] -= 1
                    labels[idx] = c
                    counts[c] += 1
                    centers[c] = X[idx]
                    taken.add(idx)
                    break
    return centers, labels.astype(np.int64)
