"""Evaluating a model and the baselines on held-out utterances."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..corpus import Observations
from ..hmm import AudioVisualMap
from ..synth import SynthesisOptions, smooth, synthesize_visual
from .baselines import BASELINES
from .metrics import pooled, score


def evaluate_predictions(
    observations: Sequence[Observations], predictions: Sequence[np.ndarray], fap_ids: Sequence[int]
) -> dict:
    """Per-utterance and pooled metrics."""
    return {
        "overall": pooled([o.visual for o in observations], predictions, fap_ids),
        "utterances": {o.name: score(o.visual, p, fap_ids) for o, p in zip(observations, predictions)},
    }


def evaluate_hmm(avmap: AudioVisualMap, observations: Sequence[Observations], options: SynthesisOptions) -> dict:
    predictions = [synthesize_visual(avmap, o.audio, options) for o in observations]
    return evaluate_predictions(observations, predictions, observations[0].fap_ids)


def evaluate_baselines(
    train: Sequence[Observations],
    test: Sequence[Observations],
    names: Sequence[str] = tuple(BASELINES),
    sigma_frames: float = 0.0,
) -> dict:
    """Fit each frame-wise baseline on ``train`` and score it on ``test`` (smoothed like the HMM
    output when ``sigma_frames`` > 0, so that only the mappings differ)."""
    audio = np.vstack([o.audio for o in train])
    visual = np.vstack([o.visual for o in train])
    results = {}
    for name in names:
        model = BASELINES[name]().fit(audio, visual)
        predictions = [smooth(model.predict(o.audio), sigma_frames) for o in test]
        results[name] = evaluate_predictions(test, predictions, test[0].fap_ids)
    return results
