"""`FeatureConfig`: the one description of a model's audio features.

Every place that computes audio features (the librosa reference, the ONNX graph, the
streaming session) is built from one of these, and the model bundle stores it, so that
training and synthesis can never disagree about what a feature vector means.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

from ..errors import InputError

EnergyMode = Literal["log_energy", "c0", "none"]


@dataclass(frozen=True)
class FeatureConfig:
    """Short-time cepstral features, time-first.

    Frames are centred: frame ``t`` covers samples around ``t * hop_length`` (the signal is
    zero-padded by ``n_fft // 2`` on both sides, as ``librosa.stft(center=True)`` does).

    Attributes
    ----------
    sr : int
        Model sample rate; any input is resampled to it.
    n_fft, win_length, hop_length : int
        STFT size, Hann window length and hop, in samples.
    n_mels : int
        Mel bands of the filterbank (librosa's Slaney mel filters).
    n_cepstra : int
        Cepstral coefficients c1..c_n kept after the DCT (c0 is governed by ``energy``).
    energy : {"log_energy", "c0", "none"}
        The first feature: the windowed frame's log-energy in dB (``10 log10(sum (w x)^2)``),
        the cepstral c0, or nothing.
    deltas : int
        0, 1 (add first differences) or 2 (add first and second differences).
    delta_width : int
        Odd window of the regression deltas; its half-width is look-ahead in streaming.
    db_floor : float
        Absolute floor in dB for every log: ``10 log10(max(power, 10 ** (db_floor / 10)))``.
        Absolute, not relative to the loudest frame (librosa's ``top_db``), so that the
        features of any stretch of a stream equal the features of the whole file.
    """

    sr: int = 16000
    n_fft: int = 512
    win_length: int = 400
    hop_length: int = 160
    n_mels: int = 40
    n_cepstra: int = 12
    energy: EnergyMode = "log_energy"
    deltas: int = 0
    delta_width: int = 5
    fmin: float = 0.0
    fmax: float | None = None
    db_floor: float = -100.0

    def __post_init__(self) -> None:
        if self.sr < 4000:
            raise InputError(f"sr must be at least 4000 Hz, got {self.sr}")
        if not 0 < self.win_length <= self.n_fft:
            raise InputError(f"win_length must be in 1..n_fft={self.n_fft}, got {self.win_length}")
        if not 0 < self.hop_length <= self.win_length:
            raise InputError(f"hop_length must be in 1..win_length={self.win_length}, got {self.hop_length}")
        if self.n_mels < 2:
            raise InputError(f"n_mels must be at least 2, got {self.n_mels}")
        if not 0 <= self.n_cepstra < self.n_mels:
            raise InputError(f"n_cepstra must be in 0..n_mels-1={self.n_mels - 1}, got {self.n_cepstra}")
        if self.energy not in ("log_energy", "c0", "none"):
            raise InputError(f"energy must be 'log_energy', 'c0' or 'none', got {self.energy!r}")
        if self.deltas not in (0, 1, 2):
            raise InputError(f"deltas must be 0, 1 or 2, got {self.deltas}")
        if self.delta_width < 3 or self.delta_width % 2 == 0:
            raise InputError(f"delta_width must be odd and at least 3, got {self.delta_width}")
        fmax = self.sr / 2 if self.fmax is None else self.fmax
        if not 0 <= self.fmin < fmax <= self.sr / 2:
            raise InputError(f"need 0 <= fmin < fmax <= sr/2, got fmin={self.fmin}, fmax={self.fmax}")
        if self.n_static == 0:
            raise InputError("the configuration yields no features (energy='none' and n_cepstra=0)")

    # -- presets -----------------------------------------------------------------------------
    @classmethod
    def paper(cls) -> FeatureConfig:
        """The paper's audio vector (section 3.1): log-energy and three cepstra, 4 dims."""
        return cls(n_cepstra=3, energy="log_energy", deltas=0)

    @classmethod
    def rich(cls) -> FeatureConfig:
        """Log-energy, 12 cepstra and their first differences: 26 dims."""
        return cls(n_cepstra=12, energy="log_energy", deltas=1)

    @classmethod
    def cepstra(cls) -> FeatureConfig:
        """Log-energy and 20 cepstra, no deltas: 21 dims, the input of the context front-end (20 cepstra
        beat 12 by 0.02-0.03 in r on GRID s1 at 1 and 5 minutes of training, docs/lipsync.md)."""
        return cls(n_cepstra=20, energy="log_energy", deltas=0)

    @classmethod
    def cepstra12(cls) -> FeatureConfig:
        """Log-energy and 12 cepstra, no deltas: 13 dims: fewer dimensions for pooled speaker-independent models
        trained on a few minutes (the default model; docs/lipsync.md says how noisy that comparison is)."""
        return cls(n_cepstra=12, energy="log_energy", deltas=0)

    @classmethod
    def preset(cls, name: str) -> FeatureConfig:
        presets = {"paper": cls.paper, "rich": cls.rich, "cepstra": cls.cepstra, "cepstra12": cls.cepstra12}
        if name not in presets:
            raise InputError(f"unknown feature preset {name!r}; choose one of {sorted(presets)}")
        return presets[name]()

    # -- derived -----------------------------------------------------------------------------
    @property
    def n_static(self) -> int:
        """Features per frame before deltas."""
        return self.n_cepstra + (0 if self.energy == "none" else 1)

    @property
    def n_features(self) -> int:
        """Features per frame, deltas included."""
        return self.n_static * (1 + self.deltas)

    @property
    def frame_rate(self) -> float:
        """Feature frames per second."""
        return self.sr / self.hop_length

    @property
    def lookahead_samples(self) -> int:
        """Samples after a frame's centre needed to compute it (window half plus delta context)."""
        return self.n_fft // 2 + self.deltas * (self.delta_width // 2) * self.hop_length

    def feature_names(self) -> list[str]:
        static = ([] if self.energy == "none" else [self.energy]) + [f"c{i}" for i in range(1, self.n_cepstra + 1)]
        names = list(static)
        for order in range(1, self.deltas + 1):
            names += [f"d{order}_{n}" for n in static]
        return names

    # -- serialisation -----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FeatureConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"unknown FeatureConfig fields: {unknown}")
        return cls(**data)
