"""The `mouthpiece` command line end to end: train -> synth (csv, .fap) -> eval -> export -> inspect."""

from __future__ import annotations

import json

import numpy as np
import pytest

from corpus_factory import make_corpus
from mouthpiece.cli import main
from mouthpiece.faps import read_fap_csv, read_fap_file


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    train = make_corpus(root / "train", 6, seed=3)
    test = make_corpus(root / "test", 2, seed=4)
    model = root / "model"
    assert main(["train", "--corpus", str(train), "--states", "6", "--iter", "15", "-o", str(model)]) == 0
    return root, train, test, model


def test_train_writes_a_model_directory(workspace):
    _, _, _, model = workspace
    assert {p.name for p in model.iterdir()} == {"manifest.json", "hmm.npz", "features.onnx"}
    manifest = json.loads((model / "manifest.json").read_text())
    assert manifest["fap_ids"] == [51, 52, 59, 60]
    assert manifest["training"]["utterances"] == 6


def test_synth_csv_and_fap_file(workspace, capsys):
    root, _, test, model = workspace
    wav = sorted(test.glob("*.wav"))[0]
    out = root / "out.csv"
    assert main(["synth", "--model", str(model), str(wav), "-o", str(out)]) == 0
    times, values, ids = read_fap_csv(out)
    assert ids == [51, 52, 59, 60] and abs(len(values) - 300) <= 1
    assert np.all(np.isfinite(values)) and values.std(axis=0).min() > 1.0  # the mouth moves
    fap = root / "out.fap"
    assert main(["synth", "--model", str(model), str(wav), "-o", str(fap), "--rate", "25"]) == 0
    values25, ids25, fps = read_fap_file(fap)
    assert fps == 25 and ids25 == [51, 52, 59, 60] and abs(len(values25) - 75) <= 1


def test_eval_prints_hmm_and_baselines(workspace, capsys):
    root, train, test, model = workspace
    report = root / "eval.json"
    assert main(["eval", "--model", str(model), "--corpus", str(test), "--json", str(report)]) == 0
    out = capsys.readouterr().out
    for name in ("hmm", "neutral", "ridge", "gmm", "loudness", "context-ridge", "context-gmm", "r 51/52"):
        assert name in out
    results = json.loads(report.read_text())
    assert set(results["baselines"]) == {"neutral", "ridge", "gmm", "loudness", "context-ridge", "context-gmm"}
    assert results["hmm"]["overall"]["r"] > 0.7
    assert results["hmm"]["overall"]["r"] > results["baselines"]["loudness"]["overall"]["r"]
    assert results["hmm"]["overall"]["nmse"] < results["baselines"]["neutral"]["overall"]["nmse"]


def test_train_defaults_to_the_context_frontend_and_keeps_the_paper_model(workspace, tmp_path):
    root, train, test, model = workspace
    manifest = json.loads((model / "manifest.json").read_text())
    assert manifest["frontend"]["offsets"] == [-10, -6, -2, 2, 6] and manifest["n_audio"] == 24
    assert manifest["feature_config"]["n_cepstra"] == 20 and manifest["decoder"] == {"method": "posterior", "lag_frames": 2}
    paper = tmp_path / "paper"
    assert main(["train", "--corpus", str(train), "--states", "4", "--iter", "5", "--preset", "paper",
                 "--context", "none", "--method", "viterbi", "-o", str(paper)]) == 0
    manifest = json.loads((paper / "manifest.json").read_text())
    assert "frontend" not in manifest and manifest["n_audio"] == 4
    wav = sorted(test.glob("*.wav"))[0]
    assert main(["synth", "--model", str(paper), str(wav), "-o", str(tmp_path / "p.csv")]) == 0


def test_export_and_inspect(workspace, capsys):
    root, _, _, model = workspace
    bundle = root / "model.zip"
    assert main(["export", str(model), "-o", str(bundle)]) == 0
    capsys.readouterr()
    assert main(["inspect", str(bundle)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert "model" in json.dumps(info)
    # synth accepts the bundle file as well as the directory
    wav = sorted((root / "test").glob("*.wav"))[0]
    assert main(["synth", "--model", str(bundle), str(wav), "-o", str(root / "b.csv")]) == 0


@pytest.mark.parametrize(
    "args, message",
    [
        (["synth", "--model", "MODEL", "missing.wav", "-o", "x.csv"], "audio file not found"),
        (["train", "--corpus", "nowhere", "-o", "m"], "corpus folder not found"),
        (["synth", "--model", "nowhere", "a.wav", "-o", "x.csv"], ""),
    ],
)
def test_errors_are_one_line(workspace, capsys, args, message):
    _, _, _, model = workspace
    args = [str(model) if a == "MODEL" else a for a in args]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"mouthpiece {args[0]}: error:") and message in err
