"""Synthesis: offline (whole recording) and streaming (one `StreamSession` per live stream)."""

from .offline import METHODS, FapTrack, SynthesisOptions, synthesize, synthesize_visual
from .model import SynthesisModel
from .smoothing import StreamingFir, apply_kernel, decimation_factor, gaussian_kernel, kernel_radius, output_kernel, smooth
from .stream import FapBlock, StreamSession

__all__ = [
    "FapBlock",
    "StreamSession",
    "StreamingFir",
    "SynthesisModel",
    "apply_kernel",
    "decimation_factor",
    "output_kernel",
    "METHODS",
    "FapTrack",
    "SynthesisOptions",
    "gaussian_kernel",
    "kernel_radius",
    "smooth",
    "synthesize",
    "synthesize_visual",
]
