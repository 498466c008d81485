"""Evaluating a model and the baselines on held-out utterances."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..corpus import Observations
from ..hmm import AudioVisualMap
from ..synth import SynthesisOptions, smooth, synthesize_visual
from .baselines import BASELINES
from .strong_baselines import STRONG_BASELINES
from .metrics import pooled, score


def evaluate_predictions(
    observations: Sequence[Observations], predictions: Sequence[np.ndarray], fap_ids: Sequence[int]
) -> dict:
    """Per-utterance and pooled metrics."""
    return {
        "overall": pooled([o.visual for o in observations], predictions, fap_ids),
        "utterances": {o.name: score(o.visual, p, fap_ids) for o, p in zip(observations, predictions)},
    }


def evaluate_hmm(avmap: AudioVisualMap, observations: Sequence[Observations], options: SynthesisOptions,
                 frontend=None) -> dict:
    predictions = [synthesize_visual(avmap, o.audio, options, frontend=frontend) for o in observations]
    return evaluate_predictions(observations, predictions, observations[0].fap_ids)


def evaluate_baselines(
    train: Sequence[Observations],
    test: Sequence[Observations],
    names: Sequence[str] = (*BASELINES, *STRONG_BASELINES),
    sigma_frames: float = 0.0,
) -> dict:
    """Fit each baseline on ``train`` and score it on ``test``: the frame-wise ones (smoothed like the HMM
    output when ``sigma_frames`` > 0, so that only the mappings differ) and the strong utterance-level ones
    (loudness envelope, context ridge, context GMM) as they are."""
    audio = np.vstack([o.audio for o in train])
    visual = np.vstack([o.visual for o in train])
    results = {}
    for name in names:
        if name in STRONG_BASELINES:
            model = STRONG_BASELINES[name]().fit([o.audio for o in train], [o.visual for o in train])
            predictions = [model.predict(o.audio) for o in test]
        else:
            model = BASELINES[name]().fit(audio, visual)
            predictions = [smooth(model.predict(o.audio), sigma_frames) for o in test]
        results[name] = evaluate_predictions(test, predictions, test[0].fap_ids)
    return results
