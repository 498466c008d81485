"""The decoder defaults: one set, read wherever a decoder setting is not given.

A bundle written without ``decoder`` / ``smoothing`` fields gets these (``bundle.write_bundle``), a
``SynthesisModel`` or the CLI reading a manifest that lacks one falls back to them, and
``SynthesisOptions`` defaults to them.  ``mouthpiece train`` has defaults of its own for the models it
fits (``cli.py``), written into every bundle it makes.  No imports: the bundle layer reads this without
loading the synthesis stack.
"""

from __future__ import annotations

METHODS = ("viterbi", "posterior")
"""Decoders: "viterbi" (the paper: the conditional mean of the decoded state) or "posterior"
(the posterior-weighted conditional means)."""

METHOD = "viterbi"
"""Default decoder."""

LAG_FRAMES = 10
"""Default look-ahead of the streaming fixed-lag decoder, in feature frames."""

SIGMA_FRAMES = 2.0
"""Default Gaussian output smoothing sigma, in feature frames (0 = none)."""
