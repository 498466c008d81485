"""Mouthpiece: a voice-driven MPEG-4 talking head.

A joint audio-visual hidden Markov model (Wang, Yang, Chiang and Tai, 2006) maps speech to
MPEG-4 Facial Animation Parameters (FAPs).  The math lives in :mod:`mouthpiece.features`,
:mod:`mouthpiece.faps`, :mod:`mouthpiece.hmm` and :mod:`mouthpiece.synth`; the web layer in
:mod:`mouthpiece.api` never does math itself.
"""

__version__ = "0.1.0"
