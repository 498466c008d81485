"""`StreamSession`: live audio in, final FAP frames out, with bounded latency and no I/O.

One object per stream holds all carried state::

    samples ─▶ [resample to the model rate] ─▶ StreamingFeatures ─▶ [StreamingFrontEnd] ─▶ audio log-densities
      ─▶ fixed-lag Viterbi (or fixed-lag forward-backward) ─▶ E[v | a, state]
      ─▶ bounded Gaussian smoothing (+ decimation to the output rate) ─▶ FapBlock

Algorithmic latency = feature look-ahead + front-end context + decoder lag + smoothing radius (all in
samples at the model rate).  With a lag at least the utterance length the output equals
:func:`mouthpiece.synth.offline.synthesize` on the same features exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..features.frontend import StreamingFrontEnd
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
        self._frontend = None if model.frontend is None else StreamingFrontEnd(model.frontend)
        if self.method == "viterbi":
            self._decoder = FixedLagViterbi(model.log_startprob, model.log_transmat, self.lag_frames)
        else:
            self._decoder = FixedLagSmoother(model.log_startprob, model.log_transmat, self.lag_frames)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []  # (audio, log_resp) awaiting a decision
        self._no_visual = np.empty((0, model.avmap.n_visual))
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
        return self.model.latency_samples(self.lag_frames, self._fir.radius)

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
        frames = self._features.push(y)
        if self._frontend is not None:
            frames = self._frontend.push(frames)
        return self._advance(frames, final=False)

    def flush(self) -> FapBlock:
        """End the stream: every remaining frame."""
        if self._closed:
            raise InputError("stream already ended (flush was called)")
        tail = np.empty(0, np.float32)
        if self._resampler is not None:
            tail = self._resampler.resample_chunk(tail, last=True)
        frames = self._features.push(tail) if tail.size else np.empty((0, self.model.feature_config.n_features), np.float32)
        frames = np.vstack([frames, self._features.flush()])
        if self._frontend is not None:
            frames = np.vstack([self._frontend.push(frames), self._frontend.flush()])
        block = self._advance(frames, final=True)
        self._closed = True
        return block

    # -- internals ----------------------------------------------------------------------------
    def _advance(self, audio: np.ndarray, final: bool) -> FapBlock:
        model = self.model
        decided = []
        if len(audio):
            audio = np.asarray(audio, dtype=np.float64)
            log_b, log_resp = model.audio_log_frame_prob(audio)
            self._pending.append((audio, log_resp))
            decided.append(self._decide(self._decoder.push(log_b)))
        if final:
            decided.append(self._decide(self._decoder.flush()))
        decided = [d for d in decided if d is not None]
        visual = np.vstack(decided) if len(decided) > 1 else (decided[0] if decided else self._no_visual)
        smoothed = self._fir.push(visual)
        if final:
            smoothed = np.vstack([smoothed, self._fir.flush()])
        return self._emit(smoothed)

    def _take_pending(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The oldest ``n`` pending (audio, log_resp) frames, in order."""
        if len(self._pending) == 1:
            audio, log_resp = self._pending[0]
        else:
            audio = np.vstack([a for a, _ in self._pending])
            log_resp = np.concatenate([r for _, r in self._pending])
        rest = (audio[n:], log_resp[n:])
        self._pending = [rest] if len(rest[0]) else []
        return audio[:n], log_resp[:n]

    def _decide(self, decisions) -> np.ndarray | None:
        """Visual frames for what the decoder committed: (t, state) pairs or posterior rows."""
        if not len(decisions):
            return None
        audio, log_resp = self._take_pending(len(decisions))
        if self.method == "viterbi":
            states = np.fromiter((s for _, s in decisions), dtype=np.int64, count=len(decisions))
            return self.model.visual_for_states(audio, states, log_resp)
        return self.model.visual_for_posteriors(audio, decisions, log_resp)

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
