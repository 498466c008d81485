"""The committed default model (models/default): it loads with the product's loader, its manifest and
member hashes hold, it animates real speech, and its model card quotes its evaluation file."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from mouthpiece.bundle import MANIFEST, load_bundle
from mouthpiece.features import load_audio
from mouthpiece.synth import SynthesisOptions, synthesize

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "models"
DEFAULT = MODELS / "default"
EVALUATION = MODELS / "default_evaluation.json"
CARD = MODELS / "MODEL_CARD.md"
SPEECH = REPO.parent / "shared" / "data" / "speech" / "english" / "arctic_a0009.wav"
LIP_FAPS = [51, 52, 59, 60]
PLAUSIBLE_STDS = 3.0
"""A synthesised FAP further than this many training standard deviations from the training mean is not a lip."""


@pytest.fixture(scope="module")
def bundle():
    return load_bundle(DEFAULT)  # validates checksums, arrays and the ONNX graph's parity with librosa


@pytest.fixture(scope="module")
def manifest():
    return json.loads((DEFAULT / MANIFEST).read_text())


def test_default_model_loads_with_the_product_loader(bundle, manifest):
    assert bundle.id == manifest["id"] == "default"
    assert bundle.feature_config.n_features == len(manifest["feature_names"])
    assert bundle.frontend is not None and bundle.frontend.n_inputs == bundle.feature_config.n_features
    assert bundle.n_audio == bundle.frontend.n_outputs == manifest["n_audio"]
    assert bundle.hmm.n_states == manifest["hmm"]["n_states"]


def test_member_files_match_the_manifest_hashes_and_sizes(manifest):
    assert sorted(p.name for p in DEFAULT.iterdir()) == sorted([MANIFEST, *manifest["members"]])
    for name, entry in manifest["members"].items():
        data = (DEFAULT / name).read_bytes()
        assert len(data) == entry["size"], name
        assert hashlib.sha256(data).hexdigest() == entry["sha256"], name


def test_manifest_names_the_four_lip_faps(bundle, manifest):
    assert manifest["fap_ids"] == LIP_FAPS and list(bundle.fap_ids) == LIP_FAPS
    assert manifest["fap_units"] == ["MNS"] * 4


def test_default_model_animates_real_speech(bundle, manifest):
    if not SPEECH.is_file():
        pytest.skip(f"real speech not present at {SPEECH} (../shared/data is only in the developers' checkout and CI)")
    samples, sr = load_audio(SPEECH)
    options = SynthesisOptions(manifest["decoder"]["method"], float(manifest["smoothing"]["sigma_frames"]))
    avmap = bundle.hmm.split(bundle.n_audio)
    track = synthesize(avmap, bundle.feature_config, bundle.fap_ids, samples, sr, options, frontend=bundle.frontend)
    seconds = len(samples) / sr
    assert track.fap_ids == LIP_FAPS and track.rate == bundle.frame_rate
    assert abs(len(track.values) - seconds * track.rate) <= 2
    values = track.values
    assert np.all(np.isfinite(values))
    mean = np.array(manifest["training"]["visual_mean"])
    std = np.array(manifest["training"]["visual_std"])
    assert np.all(np.abs(values - mean) <= PLAUSIBLE_STDS * std)
    assert np.all(values.std(axis=0) > 0.1 * std)  # the lips move with the speech, not a still face


def test_default_model_beats_a_loudness_meter_on_unseen_speakers():
    """The committed speaker-independent figures (models/make_card.py): the lips follow a new voice better
    than a loudness envelope does (issue 11's first finding was the opposite)."""
    evaluation = json.loads(EVALUATION.read_text())
    assert evaluation["hmm"]["r_lips"] > evaluation["loudness"]["r_lips"]


def test_model_card_quotes_the_evaluation_file(manifest):
    assert CARD.is_file()
    card = CARD.read_text()
    evaluation = json.loads(EVALUATION.read_text())
    assert set(evaluation) >= {"hmm", "gmm", "neutral", "loudness", "context-ridge", "context-gmm"}
    for system, figures in evaluation.items():
        row = (f"| {system} | {figures['r_lips']:.3f} | {figures['paper_mse']:.3f} | {figures['nmse']:.3f} "
               f"| {figures['r']:.3f} |")
        assert row in card, f"MODEL_CARD.md does not quote {system}: {row}"
    training = manifest["training"]
    assert f"{training['utterances']} utterances, {training['minutes']} minutes, {len(training['speakers'])} speakers" in card
