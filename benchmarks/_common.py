"""Shared set-up for the benchmarks: a model and some speech, real where available."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
sys.path.insert(0, str(REPO / "tests"))


def load_model(states: int = 16):
    """The default model if it exists, otherwise one trained on the synthetic corpus."""
    from mouthpiece.bundle import load_bundle, write_bundle
    from mouthpiece.synth import SynthesisModel

    default = REPO / "models" / "default"
    if (default / "manifest.json").is_file():
        return SynthesisModel.from_bundle(load_bundle(default)), "models/default"
    from corpus_factory import make_corpus
    from mouthpiece.features import FeatureConfig
    from mouthpiece.training import TrainOptions, fit_hmm, load_corpus_observations

    root = Path(tempfile.mkdtemp())
    config = FeatureConfig.paper()
    obs = load_corpus_observations(make_corpus(root / "c", 6, seed=7), config)
    hmm = fit_hmm(obs, TrainOptions(n_states=states, n_iter=10))
    path = write_bundle(root / "m.zip", hmm=hmm, feature_config=config, fap_ids=[51, 52, 59, 60], n_audio=4, name="bench")
    return SynthesisModel.from_bundle(load_bundle(path)), f"synthetic {states}-state model"


def load_speech(seconds: float = 10.0) -> tuple[np.ndarray, str]:
    """Real English speech at 16 kHz if present (tiled to ``seconds``), else the synthetic generator."""
    from mouthpiece.features import load_audio, resample

    path = SHARED / "speech" / "english" / "arctic_a0007.wav"
    if path.is_file():
        y, sr = load_audio(path)
        y = resample(y, sr, 16000)
        reps = int(np.ceil(seconds * 16000 / len(y)))
        return np.tile(y, reps)[: int(seconds * 16000)], str(path.name)
    from corpus_factory import make_utterance

    y, _ = make_utterance(np.random.default_rng(0), seconds=seconds)
    return y, "synthetic speech"
