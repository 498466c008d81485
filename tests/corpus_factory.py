"""A synthetic audio-visual corpus with a known audio -> lip relation, for tests without real data.

Each utterance is a sequence of "phones" of random length; each phone type has its own
spectrum (two formant tones plus noise, or silence) and its own mouth target.  The lips move
smoothly between targets (coarticulation), sampled at a video frame rate, so a model that
hears which phone is playing can predict the mouth.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d

from mouthpiece.faps import PAPER_FAPS, write_fap_csv
from mouthpiece.features import save_wav

# (formant 1 Hz, formant 2 Hz, amplitude) and the mouth target (FAP 51, 52, 59, 60) in MNS.
PHONES = [
    ((0, 0, 0.0), (0, 0, 0, 0)),  # silence: mouth closed
    ((700, 1200, 0.5), (120, -400, -40, -40)),  # open vowel
    ((300, 2300, 0.3), (40, -120, 60, 60)),  # spread vowel
    ((350, 800, 0.3), (60, -150, -80, -80)),  # rounded vowel
    ((2500, 4500, 0.08), (10, -40, 10, 10)),  # fricative
    ((200, 400, 0.1), (-30, 30, 0, 0)),  # nasal, lips pressed
]


def make_utterance(rng: np.random.Generator, seconds: float = 3.0, sr: int = 16000, fps: float = 25.0):
    """-> (audio float32 at sr, FAP values (n_frames, 4) at fps)."""
    n = int(seconds * sr)
    audio = np.zeros(n)
    target = np.zeros((n, 4))
    t = 0
    kinds = [0]
    while t < n:
        kind = 0 if (t == 0 or rng.random() < 0.15) else int(rng.integers(1, len(PHONES)))
        length = int(rng.uniform(0.08, 0.25) * sr)
        stop = min(n, t + length)
        (f1, f2, amp), mouth = PHONES[kind]
        time = np.arange(stop - t) / sr
        if amp > 0:
            tone = np.sin(2 * np.pi * f1 * time) + 0.6 * np.sin(2 * np.pi * f2 * time)
            audio[t:stop] = amp * (tone * (1 + 0.1 * rng.standard_normal()) + 0.05 * rng.standard_normal(stop - t))
        target[t:stop] = mouth
        kinds.append(kind)
        t = stop
    audio += 1e-3 * rng.standard_normal(n)  # room noise
    mouth = gaussian_filter1d(target, sigma=0.03 * sr, axis=0)  # the lips lag and blend
    frames = (np.arange(int(seconds * fps)) / fps * sr).astype(int)
    faps = mouth[frames] + rng.normal(0, 3, (len(frames), 4))
    faps -= faps[0]  # neutral = first frame
    return audio.astype(np.float32), faps


def make_corpus(folder: Path, n_utterances: int = 8, seed: int = 0, seconds: float = 3.0, speaker: str = "synth",
                style: str = "speaking") -> Path:
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n_utterances):
        audio, faps = make_utterance(rng, seconds)
        name = f"{speaker}_{k:02d}"
        save_wav(folder / f"{name}.wav", audio, 16000)
        write_fap_csv(folder / f"{name}.fap.csv", faps, PAPER_FAPS, 25.0)
        (folder / f"{name}.json").write_text(json.dumps({"speaker": speaker, "language": "en", "style": style}))
    return folder


def make_synthesis_model(root: Path, name: str, n_states: int = 6, n_iter: int = 10):
    """A small real model: a joint HMM trained on a synthetic corpus, written as a bundle and loaded back."""
    from mouthpiece.bundle import load_bundle, write_bundle
    from mouthpiece.features import FeatureConfig
    from mouthpiece.synth import SynthesisModel
    from mouthpiece.training import TrainOptions, fit_hmm, load_corpus_observations

    config = FeatureConfig.paper()
    observations = load_corpus_observations(make_corpus(root / "c", 4, seed=7), config)
    hmm = fit_hmm(observations, TrainOptions(n_states=n_states, n_iter=n_iter))
    path = write_bundle(
        root / "m.zip", hmm=hmm, feature_config=config, fap_ids=list(PAPER_FAPS), n_audio=config.n_features,
        name=name, decoder={"method": "viterbi", "lag_frames": 4}, smoothing={"sigma_frames": 2.0},
    )
    return SynthesisModel.from_bundle(load_bundle(path))
