"""Mouthpiece JointHMM vs hmmlearn GaussianHMM: EM iteration time, Viterbi decode time, log-likelihood.

Same data for both (``--sequences`` x ``--frames`` frames of ``--dims``-dimensional observations
sampled from a random full-covariance HMM), same starting parameters (Mouthpiece's k-means
initialisation), ``--iterations`` EM iterations each, hmmlearn configured for plain maximum
likelihood (no priors) so that both compute the same thing.  hmmlearn is run with both of its
implementations ("log" and "scaling"); speed-ups are against the faster one.

Per-iteration time is the median over iterations, decode time the best of ``--repeats`` runs;
both as wall-clock and as CPU time of the process (all threads; less sensitive to other
programs competing for the cores of a shared machine).  Run:

    .venv/bin/python benchmarks/hmm_vs_hmmlearn.py            # 50 x 1200 frames, 8 dims, N = 16, 32
    .venv/bin/python benchmarks/hmm_vs_hmmlearn.py --quick    # a smaller run
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
from hmmlearn import __version__ as hmmlearn_version
from hmmlearn.hmm import GaussianHMM

from mouthpiece.hmm import JointHMM


def make_data(n_states: int, dims: int, n_seq: int, n_frames: int, seed: int):
    rng = np.random.default_rng(seed)
    means = rng.normal(0, 2.0, size=(n_states, dims))
    a = rng.normal(size=(n_states, dims, dims)) * 0.4
    covars = a @ a.transpose(0, 2, 1) + 0.3 * np.eye(dims)
    transmat = rng.dirichlet(np.full(n_states, 0.3), size=n_states)
    transmat = 0.7 * np.eye(n_states) + 0.3 * transmat
    truth = JointHMM.from_params(np.full(n_states, 1 / n_states), transmat, means, covars)
    X = np.concatenate([truth.sample(n_frames, random_state=seed + 1 + s)[0] for s in range(n_seq)])
    return X, np.full(n_seq, n_frames)


class _TimedGaussianHMM(GaussianHMM):
    """hmmlearn's GaussianHMM with a timestamp after each M-step (does not change the math)."""

    def _do_mstep(self, stats):
        super()._do_mstep(stats)
        self.stamps_.append(_now())


def run_hmmlearn(X, lengths, start, implementation, n_iter):
    h = _TimedGaussianHMM(
        n_components=len(start["startprob"]), covariance_type="full", n_iter=n_iter, tol=-np.inf,
        min_covar=1e-300, startprob_prior=1.0, transmat_prior=1.0, means_prior=0.0,
        means_weight=0.0, covars_prior=0.0, covars_weight=0.0, params="stmc", init_params="",
        implementation=implementation,
    )
    h.startprob_, h.transmat_ = start["startprob"].copy(), start["transmat"].copy()
    h.means_, h.covars_ = start["means"].copy(), start["covars"].copy()
    h.stamps_ = [_now()]
    h.fit(X, lengths)
    return h, np.diff(np.array(h.stamps_), axis=0)


def run_ours(X, lengths, start, n_iter):
    stamps = []
    m = JointHMM.from_params(
        start["startprob"], start["transmat"], start["means"], start["covars"],
        n_iter=n_iter, tol=-1.0, progress=lambda i, ll: stamps.append(_now()),
    )
    stamps.append(_now())
    m.fit(X, lengths)
    return m, np.diff(np.array(stamps), axis=0)


def _now() -> tuple[float, float]:
    """(wall-clock, CPU time of this process incl. all its threads)."""
    return time.perf_counter(), time.process_time()


def best_time(fn, repeats):
    """Best (wall, cpu) seconds over ``repeats`` runs and the last result."""
    best, out = np.array([np.inf, np.inf]), None
    for _ in range(repeats):
        t = np.array(_now())
        out = fn()
        best = np.minimum(best, np.array(_now()) - t)
    return best, out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="10 x 600 frames, 16 states, 5 iterations")
    p.add_argument("--sequences", type=int, default=50)
    p.add_argument("--frames", type=int, default=1200)
    p.add_argument("--dims", type=int, default=8)
    p.add_argument("--states", type=int, nargs="+", default=[16, 32])
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3, help="decode timing: best of this many")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    if args.quick:
        args.sequences, args.frames, args.states, args.iterations = 10, 600, [16], 5

    print(f"hmmlearn {hmmlearn_version}, numpy {np.__version__}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cpus, OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', '-')}")
    print(f"data: {args.sequences} sequences x {args.frames} frames, {args.dims} dims, full covariance, "
          f"{args.iterations} EM iterations from the same start\n")

    # compile / warm up numba once (cached on disk afterwards)
    Xw, lw = make_data(3, args.dims, 2, 50, 99)
    JointHMM(3, n_iter=2, random_state=0).fit(Xw, lw).decode(Xw, lw)

    header = (f"{'N':>3} {'impl':<16} {'EM s/iter':>10} {'(cpu)':>7} {'decode s':>9} {'(cpu)':>7} "
              f"{'final logL':>16} {'|dlogL| vs ours':>16} {'max |d hist|':>13} {'paths equal':>11}")
    rows = []
    for n_states in args.states:
        X, lengths = make_data(n_states, args.dims, args.sequences, args.frames, args.seed + n_states)
        init = JointHMM(n_states, n_iter=0, random_state=args.seed).fit(X, lengths)
        start = dict(startprob=init.startprob_, transmat=init.transmat_,
                     means=init.state_means_, covars=init.state_covars_)

        ours, ours_it = run_ours(X, lengths, start, args.iterations)
        ours_dec, (ours_vlp, ours_path) = best_time(lambda: ours.decode(X, lengths), args.repeats)
        ours_ll = ours.score(X, lengths)
        result = {"ours": (np.median(ours_it, axis=0), ours_dec, ours_ll, 0.0, 0.0, True)}
        for impl in ("log", "scaling"):
            h, h_it = run_hmmlearn(X, lengths, start, impl, args.iterations)
            dec, (vlp, path) = best_time(lambda: h.decode(X, lengths), args.repeats)
            ll = h.score(X, lengths)
            hist = np.max(np.abs(np.array(h.monitor_.history) - np.array(ours.monitor_.history)))
            result[f"hmmlearn-{impl}"] = (np.median(h_it, axis=0), dec, ll, abs(ll - ours_ll), hist,
                                          bool(np.array_equal(path, ours_path)))
        rows.append((n_states, result))

    print(header)
    print("-" * len(header))
    for n_states, result in rows:
        for name, (it, dec, ll, dll, dh, same) in result.items():
            print(f"{n_states:>3} {name:<16} {it[0]:>10.4f} {it[1]:>7.3f} {dec[0]:>9.4f} {dec[1]:>7.3f} "
                  f"{ll:>16.4f} {dll:>16.3e} {dh:>13.3e} {str(same):>11}")
        ref = [result["hmmlearn-log"], result["hmmlearn-scaling"]]
        em = [min(r[0][c] for r in ref) / result["ours"][0][c] for c in (0, 1)]
        de = [min(r[1][c] for r in ref) / result["ours"][1][c] for c in (0, 1)]
        print(f"{n_states:>3} speed-up vs fastest hmmlearn: EM x{em[0]:.2f} (cpu x{em[1]:.2f}), "
              f"decode x{de[0]:.2f} (cpu x{de[1]:.2f})\n")


if __name__ == "__main__":
    main()
