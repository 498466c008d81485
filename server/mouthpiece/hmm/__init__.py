"""The joint audio-visual HMM: pure kernels, the ``JointHMM`` estimator, the audio sub-model
with its conditional-mean mapping, and fixed-lag decoders for streaming.

Public API
----------
- :class:`JointHMM` (sklearn-style estimator), :class:`ConvergenceMonitor`,
  :class:`ConvergenceWarning`
- :class:`AudioVisualMap` (``JointHMM.split(n_audio)``), :func:`conditional_mean`,
  :func:`conditional_gains`
- :class:`FixedLagViterbi`, :class:`FixedLagSmoother` (one small stateful object per stream)
- :mod:`kernels` (pure functions over time-first arrays)
"""

from . import kernels
from .mapping import AudioVisualMap, conditional_gains, conditional_mean
from .model import ConvergenceMonitor, ConvergenceWarning, JointHMM
from .streaming import FixedLagSmoother, FixedLagViterbi

__all__ = [
    "JointHMM",
    "ConvergenceMonitor",
    "ConvergenceWarning",
    "AudioVisualMap",
    "conditional_mean",
    "conditional_gains",
    "FixedLagViterbi",
    "FixedLagSmoother",
    "kernels",
]
