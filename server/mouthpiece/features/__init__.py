"""Audio features: one `FeatureConfig`, the librosa reference, and file reading."""

from .audio_io import load_audio, save_wav
from .config import FeatureConfig
from .reference import as_mono_float, mel_filterbank, mfcc, n_frames, resample

__all__ = ["FeatureConfig", "as_mono_float", "load_audio", "mel_filterbank", "mfcc", "n_frames", "resample", "save_wav"]
