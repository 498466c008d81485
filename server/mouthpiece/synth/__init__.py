"""Synthesis: offline (whole recording) and streaming (one `StreamSession` per live stream)."""

from .offline import METHODS, FapTrack, SynthesisOptions, synthesize, synthesize_visual
from .smoothing import gaussian_kernel, kernel_radius, smooth

__all__ = [
    "METHODS",
    "FapTrack",
    "SynthesisOptions",
    "gaussian_kernel",
    "kernel_radius",
    "smooth",
    "synthesize",
    "synthesize_visual",
]
