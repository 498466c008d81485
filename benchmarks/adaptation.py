"""MAP adaptation of a leave-speaker-out SI HMM vs speaker-dependent HMM and GMM baselines.

Run:  .venv/bin/python benchmarks/adaptation.py [--corpus data/corpus] [--json out.json]

Prints one table (NMSE / Pearson r on held-out segments per target speaker, and the mean) of:
SI unadapted, speaker-dependent HMM, speaker-dependent GMM, GMM on SI + speaker data, and MAP
adaptation (means only / means+covariances+transitions) at each relevance.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--corpus", default=str(REPO / "data" / "corpus"))
    p.add_argument("--relevance", type=float, nargs="+", default=[4.0, 16.0, 64.0])
    p.add_argument("--adapt-iter", type=int, default=5)
    p.add_argument("--si-iter", type=int, default=30, help="EM iterations of the SI and SD HMMs")
    p.add_argument("--no-pooled-gmm", action="store_true", help="skip the (slow) GMM on SI + speaker data")
    p.add_argument("--targets", nargs="*", help="target speakers (default: all with >= 15 s in >= 2 segments)")
    p.add_argument("--json", help="also write the full results here")
    args = p.parse_args(argv)

    from mouthpiece.eval.adaptation import AdaptationConfig, render_table, run_adaptation
    from mouthpiece.eval.experiments import ExperimentConfig, by_speaker, segment
    from mouthpiece.eval.report import MIN_SPEAKER_MINUTES
    from mouthpiece.features import FeatureConfig
    from mouthpiece.training import load_corpus_observations

    t0 = time.perf_counter()
    features = FeatureConfig.paper()
    exp = ExperimentConfig(method="posterior", n_iter=args.si_iter, frame_rate=features.frame_rate)
    config = AdaptationConfig(
        experiment=exp, relevances=tuple(args.relevance), adapt_iter=args.adapt_iter, pooled_gmm=not args.no_pooled_gmm
    )
    speakers = by_speaker(segment(load_corpus_observations(args.corpus, features), exp.segment_s, features.frame_rate))
    min_frames = MIN_SPEAKER_MINUTES * 60 * features.frame_rate
    targets = args.targets or sorted(
        (s for s, v in speakers.items() if len(v) >= 2 and sum(len(o) for o in v) >= min_frames),
        key=lambda s: -sum(len(o) for o in speakers[s]),
    )
    print(f"corpus {args.corpus}: {len(speakers)} speakers, targets {targets}; "
          f"{exp.n_states} states, {exp.method} decoding, sigma {exp.sigma_frames}, {exp.folds} folds of "
          f"{exp.segment_s:g} s segments, SI/SD EM {exp.n_iter} iterations, MAP EM {config.adapt_iter}",
          file=sys.stderr)
    results = run_adaptation(speakers, targets, config, log=lambda m: print(m, file=sys.stderr))
    print(render_table(results, targets, config.systems()))
    secs = {t: (results[t]["train_seconds"], results[t]["si_seconds"]) for t in targets}
    print("\nseconds of adaptation data per fold (mean) / of SI training data: " + ", ".join(f"{t} {a:g} / {b:g}" for t, (a, b) in secs.items()))
    print(f"total {time.perf_counter() - t0:.1f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"config": {"relevances": config.relevances, "adapt_iter": config.adapt_iter,
                                                          "si_iter": exp.n_iter}, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
