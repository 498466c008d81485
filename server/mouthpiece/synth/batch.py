"""`StreamBatch`: many live streams of one model processed together, once per tick.

A :class:`~mouthpiece.synth.stream.StreamSession` costs a few dozen small numpy / numba calls per
push whatever the chunk, so per-stream call overhead caps a core at ~100 streams.  A batch keeps
every stream's carried state in stacked arrays (one row per stream) and does the work of one tick
for all streams at once::

    push(id, samples)   copy into the stream's sample ring (cheap, no computation)
    tick()              all newly final STFT frames of all streams -> one (K, n_fft) matrix
                        -> one windowed rfft + mel + log + DCT -> one log-density call (K frames)
                        -> conditional means of every state for every frame (one product)
                        -> decoder steps vectorised across streams (one step per frame index)
                        -> bounded Gaussian FIR + decimation over every stream's carried window

Per-tick cost is a fixed number of array calls plus per-frame arithmetic; per stream only the
output ``FapBlock`` is built.  The output of each stream equals a ``StreamSession(backend="numpy")``
with the same options to round-off (BLAS products instead of row-wise einsums; Viterbi states are
identical because the recursion uses the same additions and first-maximiser rule).

A model with an audio front-end runs it between the features and the log-densities for all streams at once
(one compiled pass of the running normalisation over the tick's rows, each stream's state in its slot; the
context gathered from per-stream rings; one projection).

Limits: input at the model's sample rate (no resampling), static features only (``deltas == 0``),
and at most ``max_pending_samples`` pushed per stream between two ticks (push refuses more: the
buffers are bounded).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..features.onnx_graph import band_kernel, cepstral_kernel, padded_window
from ..features.frontend import GATE_SIGMAS, Z_LIMIT, context_index, normalise_rows
from ..features.reference import as_mono_float
from ..hmm import kernels
from .model import SynthesisModel
from .smoothing import decimation_factor, output_kernel
from .stream import FapBlock

__all__ = ["StreamBatch"]


class StreamBatch:
    """Streaming synthesis for many streams of one model, processed together per :meth:`tick`.

    Parameters
    ----------
    model : SynthesisModel or a loaded bundle
    lag_frames, method, sigma_frames, output_rate : as :class:`StreamSession` (defaults: the model's)
    backend : "numpy" (one BLAS pass per tick) or "onnx" (the model's frames graph, one run per tick)
    max_pending_samples : samples one stream may push between two ticks (bounded buffers)
    capacity : initial number of stream slots (grows by doubling)
    """

    def __init__(
        self,
        model,
        *,
        lag_frames: int | None = None,
        method: str | None = None,
        sigma_frames: float | None = None,
        output_rate: float | None = None,
        backend: str = "numpy",
        max_pending_samples: int = 16000,
        capacity: int = 16,
    ):
        if not isinstance(model, SynthesisModel):
            model = SynthesisModel.from_bundle(model)
        self.model = model
        config = model.feature_config
        if config.deltas:
            raise InputError(f"StreamBatch supports static features only (deltas=0), got deltas={config.deltas}")
        self.method = method or model.defaults.method
        if self.method not in ("viterbi", "posterior"):
            raise InputError(f"decoder method must be 'viterbi' or 'posterior', got {self.method!r}")
        self.lag_frames = model.lag_frames if lag_frames is None else int(lag_frames)
        if self.lag_frames < 0:
            raise InputError(f"lag_frames must be >= 0, got {self.lag_frames}")
        self.sigma_frames = model.defaults.sigma_frames if sigma_frames is None else float(sigma_frames)
        self.output_rate = config.frame_rate if output_rate is None else float(output_rate)
        self._step = decimation_factor(config.frame_rate, self.output_rate)
        self._kernel = output_kernel(self.sigma_frames, self._step)
        self._radius = len(self._kernel) // 2
        if backend == "numpy":
            self._static = self._numpy_static
        elif backend == "onnx":
            self._static = model.feature_backend("onnx")
        else:
            raise InputError(f"feature backend must be 'onnx' or 'numpy', got {backend!r}")
        self.backend = backend
        if int(max_pending_samples) < config.hop_length:
            raise InputError(f"max_pending_samples must be >= hop_length={config.hop_length}, got {max_pending_samples}")
        self.max_pending_samples = int(max_pending_samples)

        # Model constants.
        self._hop, self._n_fft, self._pad = config.hop_length, config.n_fft, config.n_fft // 2
        self._window = padded_window(config)
        self._bands = np.ascontiguousarray(band_kernel(config))
        self._cepstra = np.ascontiguousarray(cepstral_kernel(config))
        self._floor = 10.0 ** (config.db_floor / 10.0)
        self._log_pi = np.asarray(model.log_startprob, dtype=np.float64)
        self._log_A = np.ascontiguousarray(model.log_transmat, dtype=np.float64)
        self._A = np.exp(self._log_A)
        gains, offsets = model.avmap.gains_, model.avmap.offsets_
        N, M, nv, na = gains.shape
        self._N, self._M, self._nv = N, M, nv
        self._gains_T = np.ascontiguousarray(gains.reshape(N * M * nv, na).T)  # (na, N*M*nv)
        self._offsets = offsets.reshape(N * M * nv).astype(np.float64)

        # Ring sizes: samples (power of two), decoder window (L + 1), visual frames for the FIR.
        self._C = 1 << int(np.ceil(np.log2(self.max_pending_samples + self._n_fft + 1)))
        self._R = self.lag_frames + 1
        self._frontend = fe = model.frontend
        lookahead = 0 if fe is None else fe.lookahead_frames
        self._Rv = 2 * self._radius + self.lag_frames + lookahead + self._C // self._hop + 8
        if fe is not None:  # the front-end's carried state per slot, its normalised frames in a ring
            self._fe_offsets = np.asarray(fe.offsets, dtype=np.int64)
            self._Rz = fe.history_frames + lookahead + self._C // self._hop + 8
            self._fe_floor = np.ascontiguousarray(fe.var_floor, dtype=np.float64)
            self._fe_center = np.asarray(fe.center, dtype=np.float64)
            self._fe_projection = np.ascontiguousarray(fe.projection, dtype=np.float64)
        self._arange_fir = np.arange(-self._radius, self._radius + 1)

        self._ids: dict[int, int] = {}  # stream id -> slot
        self._slot_ids = np.full(0, -1, dtype=np.int64)
        self._free: list[int] = []
        self._next_id = 0
        self._active = np.empty(0, dtype=np.int64)
        self._cap = 0
        self._grow(max(1, int(capacity)))

    # -- properties ---------------------------------------------------------------------------
    @property
    def fap_ids(self) -> tuple[int, ...]:
        return self.model.fap_ids

    @property
    def latency_samples(self) -> int:
        """Algorithmic latency at the model rate (same as :attr:`StreamSession.latency_samples`)."""
        return self.model.latency_samples(self.lag_frames, self._radius)

    @property
    def latency_ms(self) -> float:
        return 1000.0 * self.latency_samples / self.model.feature_config.sr

    def __len__(self) -> int:
        return len(self._ids)

    # -- stream management ----------------------------------------------------------------------
    def add(self) -> int:
        """A new stream; returns its id."""
        if not self._free:
            self._grow(2 * self._cap)
        slot = self._free.pop()
        sid = self._next_id
        self._next_id += 1
        self._reset_slot(slot)
        self._ids[sid] = slot
        self._slot_ids[slot] = sid
        self._active = np.array(sorted(self._ids.values()), dtype=np.int64)
        return sid

    def remove(self, stream_id: int) -> None:
        """Drop a stream without producing its remaining frames (see :meth:`flush`)."""
        slot = self._slot(stream_id)
        del self._ids[stream_id]
        self._slot_ids[slot] = -1
        self._free.append(slot)
        self._active = np.array(sorted(self._ids.values()), dtype=np.int64)

    def push(self, stream_id: int, samples: np.ndarray) -> None:
        """Buffer audio (int16 or float, at the model rate) for the next :meth:`tick`."""
        slot = self._slot(stream_id)
        y = np.asarray(samples)
        if y.size == 0:
            return
        if y.ndim == 1 and y.dtype == np.float32 and math.isfinite(float(np.add.reduce(y))):
            pass  # the hot path: finite mono float32 (a finite sum means finite samples)
        elif y.ndim == 1 and y.dtype == np.int16:
            y = y.astype(np.float32) * np.float32(1.0 / 32768.0)  # = as_mono_float (power of two)
        else:
            y = as_mono_float(y)  # validates (names the problem) and converts
        self._write(slot, y, stream_id)
        self._received[slot] += y.size
        self._pushed[slot] = True

    def tick(self, *, pushed_only: bool = False) -> dict[int, FapBlock]:
        """Process every stream's newly final frames; returns a block per stream (possibly empty).

        ``pushed_only``: only the streams that received audio since their last tick, and a block only for
        those (a stream without new audio has no new frames; the output is the same). With short ticks most
        streams have nothing new in a given tick, and this skips their per-stream bookkeeping.
        """
        slots = self._active
        if pushed_only:
            slots = slots[self._pushed[slots]]
        if not len(slots):
            return {}
        self._pushed[slots] = False
        return self._process(slots, final=False)

    def flush(self, stream_id: int) -> FapBlock:
        """End a stream: every remaining frame (including audio pushed since the last tick); the
        stream is then removed."""
        slot = self._slot(stream_id)
        if self._received[slot] > 0:
            self._write(slot, np.zeros(self._pad, dtype=np.float32), stream_id)
        block = self._process(np.array([slot], dtype=np.int64), final=True)[stream_id]
        self.remove(stream_id)
        return block

    # -- internals: state -----------------------------------------------------------------------
    def _slot(self, stream_id) -> int:
        try:
            return self._ids[stream_id]
        except (KeyError, TypeError):
            raise InputError(f"unknown or ended stream id {stream_id!r}") from None

    def _grow(self, cap: int) -> None:
        """(Re)allocate the per-slot arrays for ``cap`` slots, keeping the existing rows."""
        N, nv, R = self._N, self._nv, self._R
        shapes = {
            "_ring": ((self._C + self._n_fft,), np.float32),  # [C, C + n_fft) mirrors [0, n_fft)
            "_written": ((), np.int64),  # padded samples in the ring (starts at n_fft // 2 zeros)
            "_received": ((), np.int64),
            "_n_frames": ((), np.int64),  # feature frames computed
            "_n_fed": ((), np.int64),  # frames fed to the decoder (= _n_frames without a front-end)
            "_delta": ((N,), np.float64),  # Viterbi scores or forward filter of the newest frame
            "_psi": ((R, N), np.intp),
            "_alpha": ((R, N), np.float64),
            "_log_b": ((R, N), np.float64),
            "_means": ((R, N, nv), np.float64),  # E[v | a_t, state] of the pending frames
            "_visual": ((self._Rv, nv), np.float64),
            "_n_visual": ((), np.int64),
            "_n_smoothed": ((), np.int64),  # feature index of the next frame to smooth
            "_pushed": ((), np.bool_),  # audio arrived since the stream's last tick
        }
        fe = self._frontend
        if fe is not None:
            d = fe.n_inputs
            shapes.update({
                "_fe_mean": ((d,), np.float64), "_fe_var": ((d,), np.float64),
                "_fe_updates": ((), np.int64),  # frames that updated the running statistics
                "_fe_z": ((self._Rz, d), np.float64),  # normalised frames, by frame index mod _Rz
                "_fe_n": ((), np.int64),  # frames normalised
                "_fe_out": ((), np.int64),  # HMM frames emitted
            })
        old = self._cap
        for name, (shape, dtype) in shapes.items():
            if self.method == "viterbi" and name in ("_alpha", "_log_b"):
                shape = (1, N)
            if self.method == "posterior" and name == "_psi":
                shape = (1, N)
            new = np.zeros((cap, *shape), dtype=dtype)
            if old:
                new[:old] = getattr(self, name)
            setattr(self, name, new)
        ids = np.full(cap, -1, dtype=np.int64)
        ids[:old] = self._slot_ids
        self._slot_ids = ids
        self._free.extend(range(cap - 1, old - 1, -1))
        self._frames_view = np.lib.stride_tricks.sliding_window_view(self._ring, self._n_fft, axis=1)
        self._cap = cap

    def _reset_slot(self, slot: int) -> None:
        self._ring[slot] = 0.0
        self._written[slot] = self._pad
        self._received[slot] = 0
        self._n_frames[slot] = 0
        self._n_fed[slot] = 0
        if self._frontend is not None:
            self._fe_mean[slot] = self._frontend.init_mean
            self._fe_var[slot] = self._frontend.init_var
            self._fe_updates[slot] = 0
            self._fe_n[slot] = 0
            self._fe_out[slot] = 0
        self._n_visual[slot] = 0
        self._n_smoothed[slot] = 0
        self._pushed[slot] = False
        self._delta[slot] = 0.0

    def _write(self, slot: int, y: np.ndarray, stream_id: int) -> None:
        w = int(self._written[slot])
        pending = w + y.size - int(self._n_frames[slot]) * self._hop
        if pending > self._C:
            raise InputError(
                f"stream {stream_id}: pushing {y.size} samples would buffer {pending}, more than the ring "
                f"holds ({self._C}, max_pending_samples={self.max_pending_samples}); call tick() more often"
            )
        C, n_fft, ring = self._C, self._n_fft, self._ring[slot]
        pos = w & (C - 1)
        first = min(y.size, C - pos)
        ring[pos : pos + first] = y[:first]
        if pos < n_fft:  # keep the mirror: a frame that starts near C reads on contiguously
            stop = min(pos + first, n_fft)
            ring[C + pos : C + stop] = y[: stop - pos]
        if first < y.size:
            rest = y[first:]
            ring[: rest.size] = rest
            ring[C : C + min(rest.size, n_fft)] = rest[:n_fft]
        self._written[slot] = w + y.size

    # -- internals: the tick ------------------------------------------------------------------
    def _numpy_static(self, frames: np.ndarray) -> np.ndarray:
        spectrum = np.fft.rfft(np.multiply(frames, self._window), axis=1)  # float32 * float64 -> float64
        power = spectrum.real**2 + spectrum.imag**2
        bands = power @ self._bands
        np.maximum(bands, self._floor, out=bands)
        log_bands = np.log10(bands)
        log_bands *= 10.0
        return log_bands @ self._cepstra

    def _process(self, slots: np.ndarray, final: bool) -> dict[int, FapBlock]:
        hop, n_fft = self._hop, self._n_fft
        # 1. newly final STFT frames of every stream, stacked: rows grouped by stream in `slots` order
        written = self._written[slots]
        n_ready = np.where(written >= n_fft, 1 + (written - n_fft) // hop, 0)
        first = self._n_frames[slots]
        counts = np.maximum(n_ready - first, 0)
        K = int(counts.sum())
        audio = None
        if K:
            row_slot = np.repeat(slots, counts)
            row_start = np.cumsum(counts) - counts
            t = np.repeat(first - row_start, counts) + np.arange(K)
            frames = self._frames_view[row_slot, (t * hop) & (self._C - 1)]  # (K, n_fft) copy
            audio = np.asarray(self._static(frames), dtype=np.float32).astype(np.float64)
            self._n_frames[slots] = first + counts
        if self._frontend is not None and (K or final):
            audio, counts = self._through_frontends(slots, counts, audio, final)
            K = int(counts.sum())
            row_start = np.cumsum(counts) - counts
        if K:
            self._n_fed[slots] += counts
            # 2. one log-density call; conditional means of every state (and component) per frame
            log_b, log_resp = self.model.audio_log_frame_prob(audio)
            means = audio @ self._gains_T
            means += self._offsets
            if self._M == 1:
                means = means.reshape(K, self._N, self._nv)
            else:
                means = np.einsum("knm,knmv->knv", np.exp(log_resp), means.reshape(K, self._N, self._M, self._nv))
            # 3. decoder steps, one per frame index, across the streams that have that frame
            self._decode(slots, counts, row_start, log_b, means)
        if final:
            for slot in slots:
                self._decode_flush(int(slot))
        return self._smooth(slots, final)

    def _through_frontends(self, slots, counts, audio, final: bool) -> tuple[np.ndarray, np.ndarray]:
        """The streams' new feature rows through the front-end, all streams at once: one compiled pass of the
        running normalisation over the rows (each stream's state carried in its slot), the normalised frames
        into each stream's ring, then the context of every frame now final (``final``: up to the stream's
        last frame, repeated at the end as the offline transform does) and one projection.  Returns the HMM
        frames grouped by stream in ``slots`` order, and their counts."""
        fe = self._frontend
        K = int(counts.sum())
        Rz = self._Rz
        if K:
            row_slot = np.repeat(slots, counts)
            row_start = np.cumsum(counts) - counts
            Z = np.empty_like(audio)
            normalise_rows(audio, row_slot, self._fe_mean, self._fe_var, self._fe_updates, float(fe.prior_frames),
                           float(fe.memory_frames), self._fe_floor, float(GATE_SIGMAS), float(Z_LIMIT), Z)
            t = np.repeat(self._fe_n[slots] - row_start, counts) + np.arange(K)
            self._fe_z[row_slot, t % Rz] = Z
            self._fe_n[slots] += counts
        n = self._fe_n[slots]
        limit = n if final else np.maximum(n - fe.lookahead_frames, 0)
        done = self._fe_out[slots]
        out_counts = np.maximum(limit - done, 0)
        self._fe_out[slots] = np.maximum(done, limit)
        Ko = int(out_counts.sum())
        if not Ko:
            return np.empty((0, fe.n_outputs)), out_counts
        o_slot = np.repeat(slots, out_counts)
        o_start = np.cumsum(out_counts) - out_counts
        t = np.repeat(done - o_start, out_counts) + np.arange(Ko)
        index = context_index(t, self._fe_offsets, np.repeat(n - 1, out_counts) if final else None)
        stacked = self._fe_z[o_slot[:, None], index % Rz].reshape(Ko, -1)
        return (stacked - self._fe_center) @ self._fe_projection, out_counts

    def _decode(self, slots, counts, row_start, log_b, means) -> None:
        L, R = self.lag_frames, self._R
        if self.method == "posterior":  # one compiled loop over streams and frames (kernels)
            kernels.fixed_lag_posterior_batch(
                slots, counts, row_start, self._n_fed[slots], log_b, np.ascontiguousarray(means), self._log_pi,
                self._A, self._log_A, L, self._delta, self._alpha, self._log_b, self._means, self._visual,
                self._n_visual)
            return
        # Viterbi: one vectorised step per frame index, across the streams that have that frame
        order = np.argsort(-counts, kind="stable")
        s_sorted, c_sorted, r_sorted = slots[order], counts[order], row_start[order]
        for j in range(int(c_sorted[0])):
            m = int(np.count_nonzero(c_sorted > j))
            P = s_sorted[:m]
            rows = r_sorted[:m] + j
            t = self._n_fed[P] - c_sorted[:m] + j  # frame index of this step per stream
            pos = t % R
            b = log_b[rows]
            self._means[P, pos] = means[rows]
            fresh = t == 0
            cand = self._delta[P][:, :, None] + self._log_A[None]
            arg = cand.argmax(axis=1)
            v = np.take_along_axis(cand, arg[:, None, :], axis=1)[:, 0] + b
            if fresh.any():
                v[fresh] = self._log_pi + b[fresh]
                arg[fresh] = 0
            v -= v.max(axis=1, keepdims=True)
            self._delta[P] = v
            self._psi[P, pos] = arg
            done = t >= L
            if not done.any():
                continue
            Pc, tc = P[done], t[done]
            s = v[done].argmax(axis=1)
            for k in range(L):
                s = self._psi[Pc, (tc - k) % R, s]
            self._push_visual(Pc, self._means[Pc, (tc - L) % R, s])

    def _decode_flush(self, slot: int) -> None:
        """The remaining pending frames of one ending stream (as the decoders' flush)."""
        L, R = self.lag_frames, self._R
        n = int(self._n_fed[slot])
        pending = min(n, L)
        if pending == 0:
            return
        frames = np.arange(n - pending, n)
        pos = frames % R
        means = self._means[slot, pos]  # (pending, N, nv)
        if self.method == "viterbi":
            states = np.empty(pending, dtype=np.int64)
            s = int(kernels._argmax_first(self._delta[slot]))
            states[-1] = s
            for k in range(pending - 1, 0, -1):
                s = int(self._psi[slot, pos[k], s])
                states[k - 1] = s
            visual = means[np.arange(pending), states]
        else:
            gamma = np.empty((pending, self._N))
            log_beta = np.zeros(self._N)
            for k in range(pending - 1, -1, -1):
                g = self._alpha[slot, pos[k]] + log_beta
                g = np.exp(g - g.max())
                gamma[k] = g / g.sum()
                if k:
                    v = self._log_A + (self._log_b[slot, pos[k]] + log_beta)[None, :]
                    log_beta = kernels.log_normalize(v, axis=1)[1]
                    log_beta -= log_beta.max()
            visual = np.einsum("kn,knv->kv", gamma, means)
        self._push_visual(np.full(pending, slot, dtype=np.int64), visual, unique=False)

    def _push_visual(self, P: np.ndarray, visual: np.ndarray, unique: bool = True) -> None:
        """Append one decided visual frame per entry of ``P`` (distinct slots unless ``unique`` is
        False, then in frame order)."""
        if unique:
            n = self._n_visual[P]
            self._visual[P, n % self._Rv] = visual
            self._n_visual[P] = n + 1
            return
        for slot, row in zip(P, visual):
            n = self._n_visual[slot]
            self._visual[slot, n % self._Rv] = row
            self._n_visual[slot] = n + 1

    def _smooth(self, slots: np.ndarray, final: bool) -> dict[int, FapBlock]:
        """Smoothed (and decimated) frames that are final, as one FapBlock per stream."""
        r, step = self._radius, self._step
        n_visual = self._n_visual[slots]
        limit = n_visual if final else np.maximum(n_visual - r, 0)
        done = self._n_smoothed[slots]
        o_first = -(-done // step)
        counts = np.maximum(-(-limit // step) - o_first, 0)
        self._n_smoothed[slots] = np.maximum(done, limit)
        K = int(counts.sum())
        nv = self._nv
        if K:
            row_slot = np.repeat(slots, counts)
            row_start = np.cumsum(counts) - counts
            out_index = np.repeat(o_first - row_start, counts) + np.arange(K)
            f = out_index * step
            last = np.repeat(n_visual - 1, counts)
            index = np.minimum(np.maximum(f[:, None] + self._arange_fir, 0), last[:, None]) % self._Rv
            windows = self._visual[row_slot[:, None], index]  # (K, 2r + 1, nv)
            values = np.einsum("kwv,w->kv", windows, self._kernel)
            stamps = out_index * (self._hop * step)
            ends = np.cumsum(counts).tolist()
            starts = [0] + ends[:-1]
            values_by = [values[a:b] for a, b in zip(starts, ends)]
            stamps_by = [stamps[a:b] for a, b in zip(starts, ends)]
        else:
            values_by = [np.empty((0, nv))] * len(slots)
            stamps_by = [np.empty(0, dtype=np.int64)] * len(slots)
        ids = self._slot_ids[slots].tolist()
        return {
            sid: FapBlock(first, stamp, value)
            for sid, first, stamp, value in zip(ids, o_first.tolist(), stamps_by, values_by)
        }
