"""`StreamSession`: live audio in, final FAP frames out, with bounded latency and no I/O.

One object per stream holds all carried state::

    samples ─▶ [resample to the model rate] ─▶ StreamingFeatures ─▶ audio log-densities
      ─▶ fixed-lag Viterbi (or fixed-lag forward-backward) ─▶ E[v | a, state]
      ─▶ bounded Gaussian smoothing (+ decimation to the output rate) ─▶ FapBlock

Algorithmic latency = feature look-ahead + decoder lag + smoothing radius (all in samples at
the model rate).  With a lag at least the utterance length the output equals
:func:`mouthpiece.synth.offline.synthesize` on the same features exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..features.reference import as_mono_float
from ..hmm.streaming import FixedLagSmoother, FixedLagViterbi
from .model import SynthesisModel
from .smoothing import StreamingFir, decimation_factor, output_kernel


@dataclass
class FapBlock:
    """Consecutive output frames.

    first_index : sequence number of the first frame (0, 1, 2, ... per stream).
    sample_index : (k,) audio time stamp of each frame's centre, in samples at the model rate.
    values : (k, n_faps) FAP values in FAPU.
    """

    first_index: int
    sample_index: np.ndarray
    values: np.ndarray

    def __len__(self) -> int:
        return len(self.values)


class StreamSession:
    """Streaming synthesis for one live stream.

    Parameters
    ----------
    model : SynthesisModel or a loaded bundle
    input_rate : sample rate of the pushed audio (resampled to the model's if different)
    output_rate : FAP frames per second; must divide the feature frame rate (default: that rate)
    lag_frames : decoder look-ahead in feature frames (default: the model's)
    method : "viterbi" or "posterior" (default: the model's)
    sigma_frames : smoothing sigma in feature frames (default: the model's)
    backend : "onnx" (the bundle's graph) or "numpy" for the features
    """

    def __init__(
        self,
        model,
        *,
        input_rate: int = 16000,
        output_rate: float | None = None,
        lag_frames: int | None = None,
        method: str | None = None,
        sigma_frames: float | None = None,
        backend: str = "onnx",
    ):
        from ..features.streaming import StreamingFeatures

        if not isinstance(model, SynthesisModel):
            model = SynthesisModel.from_bundle(model)
        self.model = model
        config = model.feature_config
        self.method = method or model.defaults.method
        if self.method not in ("viterbi", "posterior"):
            raise InputError(f"decoder method must be 'viterbi' or 'posterior', got {self.method!r}")
        self.lag_frames = model.lag_frames if lag_frames is None else int(lag_frames)
        if self.lag_frames < 0:
            raise InputError(f"lag_frames must be >= 0, got {self.lag_frames}")
        sigma = model.defaults.sigma_frames if sigma_frames is None else float(sigma_frames)
        self.output_rate = config.frame_rate if output_rate is None else float(output_rate)
        self._step = decimation_factor(config.frame_rate, self.output_rate)
        self.sigma_frames = sigma
        self._fir = StreamingFir(output_kernel(sigma, self._step), model.avmap.n_visual)
        if int(input_rate) <= 0:
            raise InputError(f"input sample rate must be positive, got {input_rate}")
        self.input_rate = int(input_rate)
        self._resampler = None
        if self.input_rate != config.sr:
            import soxr

            self._resampler = soxr.ResampleStream(self.input_rate, config.sr, 1, dtype="float32", quality="HQ")
        self._features = StreamingFeatures(config, backend=model.feature_backend(backend))
        if self.method == "viterbi":
            self._decoder = FixedLagViterbi(model.log_startprob, model.log_transmat, self.lag_frames)
        else:
            self._decoder = FixedLagSmoother(model.log_startprob, model.log_transmat, self.lag_frames)
        self._pending_audio: list[np.ndarray] = []  # audio frames waiting for their decision
        self._pending_start = 0  # feature index of the first pending audio frame
        self._smoothed_index = 0  # feature index of the next smoothed frame
        self._next_output = 0  # sequence number of the next output frame
        self._closed = False

    # -- properties ---------------------------------------------------------------------------
    @property
    def fap_ids(self) -> tuple[int, ...]:
        return self.model.fap_ids

    @property
    def latency_samples(self) -> int:
        """Algorithmic latency at the model rate: feature look-ahead + lag + smoothing radius."""
        config = self.model.feature_config
        return config.lookahead_samples + (self.lag_frames + self._fir.radius) * config.hop_length

    @property
    def latency_ms(self) -> float:
        return 1000.0 * self.latency_samples / self.model.feature_config.sr

    # -- streaming ----------------------------------------------------------------------------
    def push(self, samples: np.ndarray) -> FapBlock:
        """Feed audio (int16 or float32, any length); returns the frames that became final."""
        if self._closed:
            raise InputError("stream already ended (flush was called)")
        y = np.asarray(samples)
        if y.size == 0:
            return self._block(np.empty((0, self.model.n_faps)))
        y = as_mono_float(y)
        if self._resampler is not None:
            y = self._resampler.resample_chunk(y, last=False)
        return self._advance(self._features.push(y), final=False)

    def flush(self) -> FapBlock:
        """End the stream: every remaining frame."""
        if self._closed:
            raise InputError("stream already ended (flush was called)")
        tail = np.empty(0, np.float32)
        if self._resampler is not None:
            tail = self._resampler.resample_chunk(tail, last=True)
        frames = self._features.push(tail) if tail.size else np.empty((0, self.model.feature_config.n_features), np.float32)
        frames = np.vstack([frames, self._features.flush()])
        block = self._advance(frames, final=True)
        self._closed = True
        return block

    # -- internals ----------------------------------------------------------------------------
    def _advance(self, audio: np.ndarray, final: bool) -> FapBlock:
        avmap = self.model.avmap
        visual = np.empty((0, avmap.n_visual))
        if len(audio):
            audio = np.asarray(audio, dtype=np.float64)
            self._pending_audio.append(audio)
            log_b, _ = avmap.audio_log_frame_prob(audio)
            decided = self._decide(log_b)
        else:
            decided = self._decide(None)
        if final:
            decided = self._merge(decided, self._decide_flush())
        if decided is not None:
            visual = decided
        smoothed = self._fir.push(visual)
        if final:
            smoothed = np.vstack([smoothed, self._fir.flush()])
        return self._emit(smoothed)

    def _take_audio(self, n: int) -> np.ndarray:
        """The oldest ``n`` pending audio frames."""
        pending = np.vstack(self._pending_audio) if len(self._pending_audio) > 1 else self._pending_audio[0]
        taken, rest = pending[:n], pending[n:]
        self._pending_audio = [rest] if len(rest) else []
        self._pending_start += n
        return taken

    def _decide(self, log_b) -> np.ndarray | None:
        if log_b is None:
            return None
        avmap = self.model.avmap
        if self.method == "viterbi":
            committed = self._decoder.push(log_b)
            if not committed:
                return None
            states = np.array([s for _, s in committed])
            return avmap.visual_for_states(self._take_audio(len(states)), states)
        gamma = self._decoder.push(log_b)
        if not len(gamma):
            return None
        return avmap.visual_for_posteriors(self._take_audio(len(gamma)), gamma)

    def _decide_flush(self) -> np.ndarray | None:
        avmap = self.model.avmap
        if self.method == "viterbi":
            committed = self._decoder.flush()
            if not committed:
                return None
            states = np.array([s for _, s in committed])
            return avmap.visual_for_states(self._take_audio(len(states)), states)
        gamma = self._decoder.flush()
        if not len(gamma):
            return None
        return avmap.visual_for_posteriors(self._take_audio(len(gamma)), gamma)

    @staticmethod
    def _merge(a, b):
        parts = [x for x in (a, b) if x is not None and len(x)]
        return np.vstack(parts) if parts else None

    def _emit(self, smoothed: np.ndarray) -> FapBlock:
        """Keep every ``step``-th smoothed frame (feature index divisible by step)."""
        n = len(smoothed)
        first = self._smoothed_index
        self._smoothed_index += n
        offset = (-first) % self._step
        picked = smoothed[offset :: self._step]
        return self._block(picked)

    def _block(self, values: np.ndarray) -> FapBlock:
        k = len(values)
        first = self._next_output
        self._next_output += k
        hop = self.model.feature_config.hop_length * self._step
        sample_index = (first + np.arange(k, dtype=np.int64)) * hop
        return FapBlock(first, sample_index, np.asarray(values, dtype=np.float64))
