"""Training a joint audio-visual HMM on a corpus (paper section 4)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .corpus import Observations, list_corpus, load_observations, stack
from .errors import InputError
from .faps import PAPER_FAPS
from .features import FeatureConfig
from .features.frontend import FrontEnd, context_offsets, fit_frontend
from .hmm import AudioVisualMap, JointHMM


@dataclass(frozen=True)
class TrainOptions:
    n_states: int = 16
    covariance_type: str = "full"
    n_mix: int = 1
    n_iter: int = 100
    tol: float = 1e-4
    """Stop when the log-likelihood per training frame gains less than this in an iteration."""
    random_state: int = 0
    covar_floor: float = 1e-3
    """Relative covariance floor (:class:`~mouthpiece.hmm.JointHMM`); it binds only on near-singular data."""


@dataclass(frozen=True)
class FrontEndOptions:
    """The audio front-end between features and HMM (:mod:`mouthpiece.features.frontend`).

    The context window spans ``past`` frames back and ``future`` frames ahead of the visual frame, every
    ``stride`` frames (at 100 frames/s the defaults are -100..+60 ms: the lips move before the sound, so
    the window reaches ahead; ``future`` frames are latency).  ``n_outputs`` HMM audio dimensions: the
    ridge projection of the lips (one per FAP) plus principal components.
    """

    past: int = 12
    future: int = 6
    stride: int = 4
    n_outputs: int = 24
    projection: str = "ridge+pca"
    prior_frames: float = 100.0
    memory_frames: float = 300.0

    @property
    def offsets(self) -> tuple[int, ...]:
        return context_offsets(self.past, self.future, self.stride)

    def fit(self, observations: Sequence[Observations]) -> FrontEnd:
        return fit_frontend([o.audio for o in observations], [o.visual for o in observations], self.offsets,
                            self.n_outputs, self.projection, self.prior_frames, self.memory_frames)


@dataclass
class LipModel:
    """A trained model: the optional front-end and the joint HMM over [front-end output | FAPs]."""

    hmm: JointHMM
    frontend: FrontEnd | None
    n_audio: int

    def split(self) -> AudioVisualMap:
        return self.hmm.split(self.n_audio)


def apply_frontend(observations: Sequence[Observations], frontend: FrontEnd | None) -> list[Observations]:
    """Observations whose audio is the front-end's output (unchanged without a front-end)."""
    if frontend is None:
        return list(observations)
    return [Observations(o.name, frontend.transform(o.audio), o.visual, o.fap_ids, o.meta) for o in observations]


def fit_model(
    observations: Sequence[Observations],
    options: TrainOptions,
    frontend: FrontEndOptions | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> LipModel:
    """Fit the front-end (if any) on the training utterances, then Baum-Welch on its joint observations."""
    fitted = None if frontend is None else frontend.fit(observations)
    joint = apply_frontend(observations, fitted)
    hmm = fit_hmm(joint, options, progress=progress)
    return LipModel(hmm, fitted, joint[0].audio.shape[1])


STATE_CHOICES = (2, 4, 8, 16, 32)
AUTO_STATES_FOLDS_MAX_FRAMES = 60_000
"""Up to 10 minutes of training data (at 100 frames/s) ``auto`` cross-validates over 3 folds; above, it holds
out the last third of the utterances once (each fit is then minutes long)."""


def select_states(
    observations: Sequence[Observations],
    options: TrainOptions,
    frontend: FrontEndOptions | None,
    choices: Sequence[int] = STATE_CHOICES,
    folds: int = 3,
    sigma_frames: float = 1.6,
) -> tuple[int, dict[int, float]]:
    """The number of states for this much data: inner cross-validation over the training utterances
    (``folds`` contiguous folds, each fit on the rest; above 10 minutes one split, the last third held out),
    scored by the held-out lip correlation (mean r over the visual dimensions) of posterior decoding, over the
    choices that give each state at least as many training frames as a full-covariance Gaussian has
    parameters (the inner validation of a 20-s recording is too noisy to be trusted with 32 states).  Small
    recordings (a user's minute) get few states, so full covariances stay well estimated; tens of minutes
    of one speaker support many (GRID s1, 10 minutes: 4 states r 0.71, 8 0.74, 32 0.77 on unseen clips).
    Returns ``(n_states, {n_states: inner r})``."""
    total = sum(len(o) for o in observations)
    dims = (frontend.n_outputs if frontend is not None else observations[0].audio.shape[1]) + observations[0].visual.shape[1]
    per_state = dims * (dims + 3) // 2  # a full-covariance Gaussian's parameters
    most = max(min(choices), (2 * total // 3) // per_state)
    choices = [n for n in choices if n <= most]  # a state gets at least as many frames as it has parameters
    pieces = list(observations)
    if total > AUTO_STATES_FOLDS_MAX_FRAMES and len(pieces) >= 3:
        split = len(pieces) - len(pieces) // 3
        return _score_states([(pieces[:split], pieces[split:])], options, frontend, choices, sigma_frames)
    if len(pieces) < 2 * folds:  # a few long recordings: 3 s pieces, so that every fold has some
        pieces = [Observations(f"{o.name}#{a}", o.audio[a:a + 300], o.visual[a:a + 300], o.fap_ids, o.meta)
                  for o in observations for a in range(0, len(o), 300) if len(o) - a >= 50]
    if len(pieces) < folds:
        return min(choices), {}
    bounds = np.linspace(0, len(pieces), folds + 1).astype(int)
    splits = [(pieces[:a] + pieces[b:], pieces[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]
    return _score_states(splits, options, frontend, choices, sigma_frames)


def _score_states(splits, options, frontend, choices, sigma_frames) -> tuple[int, dict[int, float]]:
    from .synth.offline import SynthesisOptions, synthesize_visual

    scores: dict[int, float] = {}
    for n in choices:
        truths, preds = [], []
        for train, test in splits:
            if sum(len(o) for o in train) < 20 * n:
                continue
            model = fit_model(train, replace(options, n_states=n), frontend)
            avmap = model.split()
            for o in test:
                truths.append(o.visual)
                preds.append(synthesize_visual(avmap, o.audio, SynthesisOptions("posterior", sigma_frames),
                                               frontend=model.frontend))
        if truths:
            T, P = np.vstack(truths), np.vstack(preds)
            rs = [np.corrcoef(T[:, j], P[:, j])[0, 1] for j in range(T.shape[1]) if T[:, j].std() > 0 and P[:, j].std() > 0]
            scores[n] = float(np.mean(rs)) if rs else float("-inf")
    best = max(scores, key=lambda n: (scores[n], -n)) if scores else min(choices)
    return best, scores


def balance_speakers(observations: Sequence[Observations], by: str = "speaker",
                     max_frames: int | None = None) -> list[Observations]:
    """No speaker dominates a pooled corpus: each keeps its utterances (in order) up to ``max_frames``
    frames, by default the total of the second-largest speaker (so the largest is cut to the size of the
    next one and everyone else is kept whole)."""
    groups: dict[str, list[Observations]] = {}
    for o in observations:
        groups.setdefault(str(o.meta.get(by, "unknown")), []).append(o)
    totals = sorted((sum(len(o) for o in g) for g in groups.values()), reverse=True)
    if max_frames is None:
        max_frames = totals[1] if len(totals) > 1 else totals[0]
    kept = []
    for g in groups.values():
        total = 0
        for o in g:
            if total >= max_frames:
                break
            kept.append(o)
            total += len(o)
    order = {id(o): k for k, o in enumerate(observations)}
    return sorted(kept, key=lambda o: order[id(o)])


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
        covar_floor=options.covar_floor,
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
