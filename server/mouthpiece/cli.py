"""The ``mouthpiece`` command: corpus, train, synth, eval, export, inspect, experiment, serve.

Handlers are thin: they parse arguments, call the library and print.  Domain errors become
one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import zipfile
from pathlib import Path

from .errors import MouthpieceError


def _fap_list(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"FAP list must be comma-separated integers, got {text!r}") from None


# -- model directories ------------------------------------------------------------------------------

def save_model_dir(model_dir: Path, **bundle_kwargs) -> Path:
    """Write a model as a directory: the members of a bundle, unzipped (``export`` zips it)."""
    from .bundle import write_bundle

    model_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        archive = Path(tmp) / "model.zip"
        write_bundle(archive, **bundle_kwargs)
        with zipfile.ZipFile(archive) as zf:
            zf.extractall(model_dir)
    return model_dir


def load_model(path: str | Path):
    """A model directory or bundle file -> validated ``Bundle``."""
    from .bundle import load_bundle

    return load_bundle(Path(path))


# -- handlers ---------------------------------------------------------------------------------------

def _context(text: str):
    """``PAST,FUTURE,STRIDE`` in feature frames, or ``none`` (the paper: the HMM reads the raw features)."""
    if text.strip().lower() == "none":
        return None
    try:
        past, future, stride = (int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"context must be PAST,FUTURE,STRIDE (frames) or none, got {text!r}") from None
    return past, future, stride


def _states(text: str):
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"states must be a positive integer or auto, got {text!r}")
    return value


def cmd_train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .features import FeatureConfig
    from .training import FrontEndOptions, TrainOptions, fit_model, load_corpus_observations, training_summary

    config = FeatureConfig.preset(args.preset)
    observations = load_corpus_observations(args.corpus, config, args.faps)
    print(f"corpus {args.corpus}: {len(observations)} utterances, {sum(len(o) for o in observations)} frames")
    if args.balance:
        from .training import balance_speakers

        observations = balance_speakers(observations)
        print(f"speakers balanced: {len(observations)} utterances, {sum(len(o) for o in observations)} frames kept "
              "(no speaker beyond the second-largest one's duration)")
    options = TrainOptions(
        n_states=8 if args.states == "auto" else int(args.states),
        covariance_type=args.covariance,
        n_mix=args.mix,
        n_iter=args.iter,
        tol=args.tol,
        random_state=args.seed,
    )
    frontend = None
    if args.context is not None:
        past, future, stride = args.context
        frontend = FrontEndOptions(past=past, future=future, stride=stride, n_outputs=args.dims)
    if args.states == "auto":
        from dataclasses import replace

        from .training import select_states

        n_states, scores = select_states(observations, options, frontend)
        options = replace(options, n_states=n_states)
        searched = ", ".join(f"{n}: r {r:.3f}" for n, r in scores.items()) or "no search above 10 minutes"
        print(f"states: {n_states} ({searched})")
    bar = tqdm(total=options.n_iter, desc="Baum-Welch", unit="it", file=sys.stderr, disable=None)  # off without a TTY

    def progress(iteration: int, log_likelihood: float) -> None:
        bar.update(1)
        bar.set_postfix(log_likelihood=f"{log_likelihood:.6g}")

    model = fit_model(observations, options, frontend, progress=progress)
    bar.close()
    hmm = model.hmm
    summary = training_summary(observations, config, corpus=str(args.corpus))
    save_model_dir(
        Path(args.output),
        hmm=hmm,
        feature_config=config,
        fap_ids=list(args.faps),
        n_audio=model.n_audio,
        frontend=model.frontend,
        name=args.name or Path(args.output).name,
        decoder={"method": args.method, "lag_frames": args.lag},
        smoothing={"sigma_frames": args.sigma},
        training={**summary, "options": options.__dict__, "frontend": None if frontend is None else frontend.__dict__,
                  "converged": bool(hmm.monitor_.converged)},
    )
    print(f"model written to {args.output} (log-likelihood {hmm.monitor_.history[-1]:.6g} after {len(hmm.monitor_.history)} iterations)")
    return 0


def _synthesis_options(bundle, args):
    from . import decoder_defaults
    from .synth import SynthesisOptions

    decoder = bundle.manifest.get("decoder", {})
    smoothing = bundle.manifest.get("smoothing", {})
    return SynthesisOptions(
        method=args.method or decoder.get("method", decoder_defaults.METHOD),
        sigma_frames=args.sigma if args.sigma is not None else smoothing.get("sigma_frames", decoder_defaults.SIGMA_FRAMES),
    )


def cmd_synth(args: argparse.Namespace) -> int:
    from .faps import write_fap_csv, write_fap_file
    from .features import load_audio
    from .synth import synthesize

    bundle = load_model(args.model)
    samples, sr = load_audio(args.input)
    avmap = bundle.hmm.split(bundle.n_audio)
    track = synthesize(
        avmap, bundle.feature_config, bundle.fap_ids, samples, sr, _synthesis_options(bundle, args), output_rate=args.rate,
        frontend=bundle.frontend,
    )
    out = Path(args.output)
    if out.suffix == ".fap":
        write_fap_file(out, track.values, track.fap_ids, track.rate, name=out.stem)
    else:
        write_fap_csv(out, track.values, track.fap_ids, track.rate)
    print(f"{len(track.values)} frames at {track.rate:g} fps written to {out}")
    return 0


def lip_r(overall: dict) -> float:
    """Mean r over FAPs 51 and 52 (the lips' opening) of a metrics dict, NaN when it has neither."""
    per = overall.get("per_fap", {})
    values = [per[k]["r"] for k in ("51", "52") if k in per]
    return sum(values) / len(values) if values else float("nan")


def cmd_eval(args: argparse.Namespace) -> int:
    from .eval import evaluate_baselines, evaluate_hmm
    from .training import load_corpus_observations

    bundle = load_model(args.model)
    config = bundle.feature_config
    test = load_corpus_observations(args.corpus, config, bundle.fap_ids)
    avmap = bundle.hmm.split(bundle.n_audio)
    options = _synthesis_options(bundle, args)
    results = {"model": bundle.id, "options": options.__dict__,
               "hmm": evaluate_hmm(avmap, test, options, frontend=bundle.frontend)}
    train_corpus = args.train_corpus or bundle.manifest.get("training", {}).get("corpus")
    if train_corpus and Path(train_corpus).is_dir():
        train = load_corpus_observations(train_corpus, config, bundle.fap_ids)
        results["baselines"] = evaluate_baselines(train, test, sigma_frames=options.sigma_frames)
        results["baselines_trained_on"] = str(train_corpus)
    else:
        results["baselines"] = {}
        print("baselines skipped: no training corpus (--train-corpus) available", file=sys.stderr)
    _print_eval(results)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


def _print_eval(results: dict) -> None:
    rows = [("hmm", results["hmm"])] + list(results["baselines"].items())
    print(f"{'system':<14} {'paper MSE':>10} {'NMSE':>8} {'r':>7} {'r 51/52':>8}")
    for name, res in rows:
        o = res["overall"]
        print(f"{name:<14} {o['paper_mse']:>10.3f} {o['nmse']:>8.3f} {o['r']:>7.3f} {lip_r(o):>8.3f}")
    print("per utterance (hmm):")
    for name, u in results["hmm"]["utterances"].items():
        print(f"  {name:<30} paper MSE {u['paper_mse']:8.3f}  NMSE {u['nmse']:6.3f}  r {u['r']:6.3f}")


def cmd_export(args: argparse.Namespace) -> int:
    from .bundle import export_bundle

    out = export_bundle(Path(args.model_dir), Path(args.output))
    print(f"bundle written to {out}")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from .bundle import inspect_bundle

    print(json.dumps(inspect_bundle(Path(args.bundle)), indent=2))
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from .eval.report import run_experiments

    run_experiments(args.corpus, args.output, quick=args.quick, log=lambda m: print(m, file=sys.stderr))
    print(f"results written to {Path(args.output) / 'results.md'}")
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from .api.server import serve, settings_from_args

    try:
        settings = settings_from_args(args)
    except ValidationError as exc:
        for err in exc.errors():
            where = ".".join(str(x) for x in err.get("loc", ())) or "settings"
            print(f"mouthpiece serve: refusing to start: {where}: {err['msg'].removeprefix('Value error, ')}", file=sys.stderr)
        return 2
    serve(settings)
    return 0


# -- parser -----------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mouthpiece", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train a joint audio-visual HMM on a corpus")
    p.add_argument("--corpus", required=True, help="folder of NAME.wav + NAME.fap.csv (+ NAME.json)")
    p.add_argument("--states", type=_states, default="auto",
                   help="number of HMM states (paper: 16), or auto: 2, 4 or 8 chosen by inner cross-validation "
                        "on the training data (8 above 10 minutes)")
    p.add_argument("--preset", default="cepstra",
                   help="audio feature preset: cepstra (log-energy + 20 cepstra, 21 dims), paper (4 dims) or rich (26 dims)")
    p.add_argument("--context", type=_context, default=(12, 6, 4), metavar="PAST,FUTURE,STRIDE",
                   help="front-end context window in feature frames (default 12,6,4: -100..+60 ms every 40 ms); "
                        "'none' feeds the raw features to the HMM as the paper does")
    p.add_argument("--dims", type=int, default=24, help="HMM audio dimensions the front-end projects to")
    p.add_argument("--balance", action="store_true",
                   help="pooled corpora: cut every speaker to at most the second-largest speaker's duration")
    p.add_argument("--faps", type=_fap_list, default=[51, 52, 59, 60], help="FAP ids, e.g. 51,52,59,60")
    p.add_argument("--covariance", choices=["full", "diag"], default="full")
    p.add_argument("--mix", type=int, default=1, help="Gaussians per state (paper: 1)")
    p.add_argument("--iter", type=int, default=100, help="maximum Baum-Welch iterations")
    p.add_argument("--tol", type=float, default=1e-4, help="stop when the log-likelihood per frame gains less")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--method", choices=["viterbi", "posterior"], default="posterior", help="default decoder (paper: viterbi)")
    p.add_argument("--lag", type=int, default=2, help="default streaming decoder look-ahead in frames")
    p.add_argument("--sigma", type=float, default=1.6, help="default smoothing sigma in frames")
    p.add_argument("--name", help="model name (default: the output folder's name)")
    p.add_argument("-o", "--output", required=True, help="model directory to write")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("synth", help="synthesise FAPs for a wav file")
    p.add_argument("--model", required=True, help="model directory or bundle")
    p.add_argument("input", help="audio file")
    p.add_argument("-o", "--output", required=True, help="OUT.csv (time_s,fap...) or OUT.fap (MPEG-4 FAP file)")
    p.add_argument("--method", choices=["viterbi", "posterior"], help="decoder (default: the model's)")
    p.add_argument("--sigma", type=float, help="smoothing sigma in frames (default: the model's)")
    p.add_argument("--rate", type=float, help="output frame rate (default: the feature rate)")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("eval", help="evaluate a model (and the baselines) on a corpus")
    p.add_argument("--model", required=True)
    p.add_argument("--corpus", required=True, help="held-out corpus")
    p.add_argument("--train-corpus", help="corpus to fit the baselines on (default: the model's training corpus)")
    p.add_argument("--method", choices=["viterbi", "posterior"])
    p.add_argument("--sigma", type=float)
    p.add_argument("--json", help="write all figures to this JSON file")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("export", help="pack a model directory into one bundle file")
    p.add_argument("model_dir")
    p.add_argument("-o", "--output", required=True)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("inspect", help="show a bundle's manifest and checks")
    p.add_argument("bundle")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("experiment", help="the paper's experiments (Tables 3-8) on a corpus -> results.md + plots")
    p.add_argument("--corpus", required=True)
    p.add_argument("-o", "--output", default="docs", help="folder for results.md, results.json and PNG plots")
    p.add_argument("--quick", action="store_true", help="fewer iterations and settings")
    p.set_defaults(func=cmd_experiment)

    from .api.server import add_serve_arguments

    p = add_serve_arguments(sub.add_parser("serve", help="run the HTTP/WebSocket server"))
    p.set_defaults(func=cmd_serve)

    try:
        from .video.corpus import add_corpus_parser
    except ImportError as exc:  # the other commands stay usable; `corpus` says what is missing
        missing = f"the corpus command cannot be loaded: {exc}"

        def corpus_unavailable(args: argparse.Namespace, message: str = missing) -> int:
            raise MouthpieceError(message)

        p = sub.add_parser("corpus", help=f"build a training corpus (unavailable: {exc})")
        p.add_argument("arguments", nargs=argparse.REMAINDER)
        p.set_defaults(func=corpus_unavailable)
    else:
        add_corpus_parser(sub)

    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except MouthpieceError as exc:
        print(f"mouthpiece {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
