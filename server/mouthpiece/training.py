"""Training a joint audio-visual HMM on a corpus (paper section 4)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .corpus import Observations, list_corpus, load_observations, stack
from .errors import InputError
from .faps import PAPER_FAPS
from .features import FeatureConfig
from .hmm import JointHMM


@dataclass(frozen=True)
class TrainOptions:
    n_states: int = 16
    covariance_type: str = "full"
    n_mix: int = 1
    n_iter: int = 100
    tol: float = 1e-4
    """Stop when the log-likelihood per training frame gains less than this in an iteration."""
    random_state: int = 0


def load_corpus_observations(
    corpus_dir: str | Path, config: FeatureConfig, fap_ids: Sequence[int] = PAPER_FAPS
) -> list[Observations]:
    """Every utterance of a corpus as aligned observations."""
    return [load_observations(u, config, fap_ids) for u in list_corpus(corpus_dir)]


def fit_hmm(
    observations: Sequence[Observations],
    options: TrainOptions,
    progress: Callable[[int, float], None] | None = None,
) -> JointHMM:
    """Baum-Welch on the joint observations of several utterances."""
    X, lengths = stack(observations)
    if len(X) < options.n_states * 5:
        raise InputError(f"{len(X)} frames are too few to train {options.n_states} states (need >= {options.n_states * 5})")
    model = JointHMM(
        n_states=options.n_states,
        covariance_type=options.covariance_type,
        n_mix=options.n_mix,
        n_iter=options.n_iter,
        tol=options.tol * len(X),  # JointHMM's tol is on the total log-likelihood
        random_state=options.random_state,
        progress=progress,
    )
    return model.fit(X, lengths)


def training_summary(observations: Sequence[Observations], config: FeatureConfig, corpus: str | None = None) -> dict:
    """What the model was trained on, for the model card and the bundle manifest."""
    frames = sum(len(o) for o in observations)
    return {
        "corpus": corpus,
        "utterances": len(observations),
        "frames": int(frames),
        "minutes": round(frames / config.frame_rate / 60.0, 3),
        "speakers": dict(Counter(str(o.meta.get("speaker", "unknown")) for o in observations)),
        "languages": dict(Counter(str(o.meta.get("language", "unknown")) for o in observations)),
        "styles": dict(Counter(str(o.meta.get("style", "speaking")) for o in observations)),
        "visual_mean": np.vstack([o.visual for o in observations]).mean(axis=0).round(3).tolist(),
        "visual_std": np.vstack([o.visual for o in observations]).std(axis=0).round(3).tolist(),
    }
