"""The audio features as an ONNX graph, built from a `FeatureConfig`, and its onnxruntime runner.

The graph computes exactly what :mod:`mouthpiece.features.reference` computes with librosa:

    pcm (n_samples,) float32
      -> zero-pad n_fft // 2 both sides (``center=True``, ``pad_mode="constant"``)
      -> frames (n_frames, win_length): only the non-zero part of the centred Hann window
      -> one MatMul with a constant [w·cos | w·sin] DFT kernel -> power |X_k|^2
         (or, ``dft="fft"``, window then the ONNX DFT op; the streaming frames graph's default)
      -> one MatMul with [librosa mel filters | Parseval energy weights]
      -> 10 log10(max(x, 10^(db_floor/10)))
      -> one MatMul with [DCT-II ortho rows kept | energy pass-through]   = static features
      -> deltas: edge-replicated Savitzky-Golay regression (librosa.feature.delta, mode="nearest")
    features (n_frames, n_features) float32

Precision.  By default the arithmetic after the input cast is float64 (``compute_dtype="float64"``);
float32 is available.  In float32 the DFT of a 400-tap frame carries an absolute error of about
``eps32 * sum|w x|`` in every bin, so bins far below the frame's loudest one (the high bands of a
pure tone, or a clipped square wave's gaps) come out with a large *relative* error, and the log
turns it into decibels: the measured float32 error reaches 1e-2..1 dB on tones and clipped signals
(see ``benchmarks/features_onnx.py --precision``), while speech stays near 1e-3.  Float64 removes the
error source instead of tuning around it (max error ~1e-5 — the float32 rounding of the output),
and costs little: the per-frame work is a (1x400)·(400x514) product.

Two graphs are built from one set of constants:

* :func:`build_feature_graph` — offline: PCM in, features out (``pcm`` -> ``features``).
* :func:`build_frames_graph` — streaming: a frame matrix ``frames (k, n_fft)`` in, the static
  features ``static (k, n_static)`` out, in the compute dtype; the streaming runner adds deltas over a
  carried window in numpy (:mod:`mouthpiece.features.streaming`).

Saved with IR version 8 / opset 17, which onnxruntime-web also loads (it refuses IR 14).
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import lru_cache
from typing import Literal

import librosa
import numpy as np
import onnx
import scipy.fft
import scipy.signal
from onnx import TensorProto, helper, numpy_helper

from ..errors import AudioError, ModelError
from .config import FeatureConfig
from .reference import as_mono_float, mel_filterbank

OPSET = 17
IR_VERSION = 8
PCM_INPUT = "pcm"
FEATURES_OUTPUT = "features"
FRAMES_INPUT = "frames"
STATIC_OUTPUT = "static"

ComputeDtype = Literal["float64", "float32"]
_ONNX_DTYPE = {"float64": TensorProto.DOUBLE, "float32": TensorProto.FLOAT}


# -- constants (pure functions of the config) -------------------------------------------------------
def window_region(config: FeatureConfig) -> tuple[int, int]:
    """``(offset, length)`` of the Hann window inside the ``n_fft`` frame (librosa's ``pad_center``)."""
    return (config.n_fft - config.win_length) // 2, config.win_length


@lru_cache(maxsize=16)
def padded_window(config: FeatureConfig) -> np.ndarray:
    """The periodic Hann window of ``win_length`` centred in ``n_fft`` zeros, float64 — as librosa.stft."""
    window = librosa.filters.get_window("hann", config.win_length, fftbins=True)
    return librosa.util.pad_center(window, size=config.n_fft).astype(np.float64)


@lru_cache(maxsize=16)
def dft_kernel(config: FeatureConfig) -> np.ndarray:
    """``(win_length, 2 * n_bins)`` float64: ``[w_n cos(2 pi k n / N) | w_n sin(2 pi k n / N)]``.

    Rows cover the window's non-zero region only (``n = offset .. offset + win_length - 1``); the
    angle is reduced exactly with integer ``(k n) mod N`` before the trigonometry.
    """
    offset, length = window_region(config)
    n = np.arange(offset, offset + length, dtype=np.int64)
    k = np.arange(config.n_fft // 2 + 1, dtype=np.int64)
    angle = 2.0 * np.pi * ((n[:, None] * k[None, :]) % config.n_fft) / config.n_fft
    w = padded_window(config)[offset : offset + length, None]
    # The sign of the imaginary part does not matter for the power.
    return np.concatenate([w * np.cos(angle), w * np.sin(angle)], axis=1)


@lru_cache(maxsize=16)
def band_kernel(config: FeatureConfig) -> np.ndarray:
    """``(n_bins, n_mels + 1)`` float64: librosa's mel filters, then the Parseval energy weights.

    ``sum_n (w x)^2 = (2 sum_k |X_k|^2 - |X_0|^2 - |X_N/2|^2) / N`` over the one-sided spectrum, the
    formula of :func:`mouthpiece.features.reference.static_features`.
    """
    n_bins = config.n_fft // 2 + 1
    energy = np.full(n_bins, 2.0 / config.n_fft)
    energy[0] -= 1.0 / config.n_fft
    energy[-1] -= 1.0 / config.n_fft
    return np.concatenate([mel_filterbank(config).T, energy[:, None]], axis=1)


@lru_cache(maxsize=16)
def cepstral_kernel(config: FeatureConfig) -> np.ndarray:
    """``(n_mels + 1, n_static)`` float64 mapping ``[log_mel | log_energy]`` (dB) to the static features.

    Columns: the energy term (log-energy pass-through or DCT row 0), then DCT-II (ortho) rows 1..n_cepstra.
    """
    dct = scipy.fft.dct(np.eye(config.n_mels), type=2, norm="ortho", axis=0)  # c = dct @ log_mel; row k = basis k
    columns = []
    if config.energy == "log_energy":
        e = np.zeros(config.n_mels + 1)
        e[-1] = 1.0
        columns.append(e)
    elif config.energy == "c0":
        columns.append(np.append(dct[0], 0.0))
    for j in range(1, config.n_cepstra + 1):
        columns.append(np.append(dct[j], 0.0))
    return np.stack(columns, axis=1)


@lru_cache(maxsize=16)
def delta_kernels(config: FeatureConfig) -> tuple[np.ndarray, ...]:
    """Per delta order, the ``delta_width`` taps that librosa.feature.delta (Savitzky-Golay) applies."""
    return tuple(
        scipy.signal.savgol_coeffs(config.delta_width, order, deriv=order, use="dot")
        for order in range(1, config.deltas + 1)
    )


# -- graph building ----------------------------------------------------------------------------------
class _Builder:
    """Collects nodes and initialisers with unique names."""

    def __init__(self, compute_dtype: ComputeDtype):
        self.np_dtype = np.dtype(compute_dtype)
        self.onnx_dtype = _ONNX_DTYPE[compute_dtype]
        self.nodes: list[onnx.NodeProto] = []
        self.inits: list[onnx.TensorProto] = []
        self._n = 0

    def name(self, stem: str) -> str:
        self._n += 1
        return f"{stem}_{self._n}"

    def const(self, stem: str, value: np.ndarray) -> str:
        name = self.name(stem)
        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(value), name))
        return name

    def real(self, stem: str, value) -> str:
        return self.const(stem, np.asarray(value, dtype=self.np_dtype))

    def i64(self, stem: str, value) -> str:
        return self.const(stem, np.asarray(value, dtype=np.int64))

    def op(self, op_type: str, inputs: list[str], stem: str | None = None, out: str | None = None, **attrs) -> str:
        out = out or self.name(stem or op_type.lower())
        self.nodes.append(helper.make_node(op_type, inputs, [out], **attrs))
        return out


def _power(b: _Builder, frames: str, config: FeatureConfig, dft: str) -> str:
    """frames -> one-sided power spectrum ``(T, n_bins)``.

    ``dft="matmul"``: frames are the window region ``(T, win_length)``; one MatMul with the windowed
    [cos | sin] kernel.  ``dft="fft"``: frames are ``(T, n_fft)``; window, then the ONNX DFT op.
    """
    n_bins = config.n_fft // 2 + 1
    if dft == "fft":
        windowed = b.op("Mul", [frames, b.real("window", padded_window(config))], "windowed")
        spec = b.op("DFT", [b.op("Unsqueeze", [windowed, b.i64("ax", [-1])], "windowed3")], "spec", onesided=1, axis=1)
        sq = b.op("Mul", [spec, spec], "spec_sq")
        return b.op("ReduceSum", [sq, b.i64("ax", [-1])], "power", keepdims=0)
    spec = b.op("MatMul", [frames, b.real("dft_kernel", dft_kernel(config))], "spec")
    sq = b.op("Mul", [spec, spec], "spec_sq")
    re2 = b.op("Slice", [sq, b.i64("s0", [0]), b.i64("s1", [n_bins]), b.i64("ax", [1])], "re2")
    im2 = b.op("Slice", [sq, b.i64("s0", [n_bins]), b.i64("s1", [2 * n_bins]), b.i64("ax", [1])], "im2")
    return b.op("Add", [re2, im2], "power")


def _static_from_frames(b: _Builder, frames: str, config: FeatureConfig, dft: str = "matmul") -> str:
    """frames (see :func:`_power`) in the compute dtype -> static features ``(T, n_static)``."""
    power = _power(b, frames, config, dft)
    bands = b.op("MatMul", [power, b.real("band_kernel", band_kernel(config))], "bands")
    floored = b.op("Max", [bands, b.real("amin", 10.0 ** (config.db_floor / 10.0))], "floored")
    log_bands = b.op("Log", [floored], "ln_bands")
    db = b.op("Mul", [log_bands, b.real("db_per_neper", 10.0 / np.log(10.0))], "log_bands_db")
    return b.op("MatMul", [db, b.real("cepstral_kernel", cepstral_kernel(config))], "static")


def _deltas(b: _Builder, static: str, n_frames: str, config: FeatureConfig) -> str:
    """static ``(T, S)`` -> ``(T, S * (1 + deltas))`` with edge-replicated regression deltas."""
    if config.deltas == 0:
        return static
    h = config.delta_width // 2
    padded = b.op("Pad", [static, b.i64("pads", [h, 0, h, 0])], "static_edge", mode="edge")
    axis0 = b.i64("ax", [0])
    shifted = []
    for k in range(config.delta_width):
        start = b.i64("start", [k])
        end = b.op("Add", [n_frames, start], "end")
        shifted.append(b.op("Slice", [padded, start, end, axis0], f"shift{k}"))
    parts = [static]
    for order, taps in enumerate(delta_kernels(config), start=1):
        acc = None
        for k, tap in enumerate(taps):  # left-to-right accumulation; the numpy runner uses the same order
            term = b.op("Mul", [shifted[k], b.real("tap", tap)], f"d{order}_term")
            acc = term if acc is None else b.op("Add", [acc, term], f"d{order}_acc")
        parts.append(acc)
    return b.op("Concat", parts, "with_deltas", axis=1)


def _model(b: _Builder, inputs, outputs, doc: str, config: FeatureConfig, compute_dtype: str) -> onnx.ModelProto:
    graph = helper.make_graph(b.nodes, "mouthpiece_features", inputs, outputs, initializer=b.inits)
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="mouthpiece",
        doc_string=doc,
    )
    model.ir_version = IR_VERSION
    meta = {"feature_config": _config_json(config), "compute_dtype": compute_dtype}
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model, full_check=True)
    return model


def _config_json(config: FeatureConfig) -> str:
    import json

    return json.dumps(config.to_dict(), sort_keys=True)


def build_feature_graph(
    config: FeatureConfig, *, compute_dtype: ComputeDtype = "float64", dft: str = "matmul"
) -> onnx.ModelProto:
    """The offline graph: ``pcm`` float32 ``(n_samples,)`` at ``config.sr`` -> ``features`` float32
    ``(n_frames, config.n_features)`` with ``n_frames = 1 + n_samples // hop_length`` (even ``n_fft``).

    Any ``n_samples >= 1`` is accepted; the graph does not resample.  ``dft``: "matmul" (one GEMM
    over all frames; fastest offline) or "fft" (the DFT op).
    """
    _check_options(compute_dtype, dft)
    b = _Builder(compute_dtype)
    pad = config.n_fft // 2
    offset, length = window_region(config) if dft == "matmul" else (0, config.n_fft)

    x = b.op("Cast", [PCM_INPUT], "pcm_cast", to=b.onnx_dtype)
    padded = b.op("Pad", [x, b.i64("pads", [pad, pad])], "padded", mode="constant")
    n_padded = b.op("Shape", [padded], "n_padded")
    # n_frames = 1 + (n_padded - n_fft) // hop   (int64 Div truncates; the operand is >= 0)
    span = b.op("Sub", [n_padded, b.i64("n_fft", [config.n_fft])], "span")
    n_frames = b.op("Add", [b.op("Div", [span, b.i64("hop", [config.hop_length])], "q"), b.i64("one", [1])], "n_frames")
    n_frames_scalar = b.op("Squeeze", [n_frames, b.i64("ax", [0])], "n_frames_scalar")
    t = b.op("Range", [b.i64("zero", 0), n_frames_scalar, b.i64("one", 1)], "t")
    starts = b.op("Unsqueeze", [b.op("Mul", [t, b.i64("hop", config.hop_length)], "t_hop"), b.i64("ax", [1])], "starts")
    taps = b.i64("taps", np.arange(offset, offset + length)[None, :])
    index = b.op("Add", [starts, taps], "frame_index")
    frames = b.op("Gather", [padded, index], "frames", axis=0)

    static = _static_from_frames(b, frames, config, dft)
    feats = _deltas(b, static, n_frames, config)
    b.op("Cast", [feats], out=FEATURES_OUTPUT, to=TensorProto.FLOAT)

    inputs = [helper.make_tensor_value_info(PCM_INPUT, TensorProto.FLOAT, ["n_samples"])]
    outputs = [helper.make_tensor_value_info(FEATURES_OUTPUT, TensorProto.FLOAT, ["n_frames", config.n_features])]
    return _model(b, inputs, outputs, "PCM -> audio features (mouthpiece FeatureConfig)", config, compute_dtype)


def build_frames_graph(
    config: FeatureConfig, *, compute_dtype: ComputeDtype = "float64", dft: str = "fft"
) -> onnx.ModelProto:
    """The streaming graph: ``frames`` float32 ``(k, n_fft)`` (already centred/padded) -> ``static``
    ``(k, n_static)`` in the compute dtype (deltas are added by the caller).

    ``dft="fft"`` by default: for one frame per run the DFT op costs ~70 us against ~280 us for the
    float64 (400 x 514) MatMul kernel, with the same accuracy (~1e-15 relative in float64)."""
    _check_options(compute_dtype, dft)
    b = _Builder(compute_dtype)
    offset, length = window_region(config)
    x = b.op("Cast", [FRAMES_INPUT], "frames_cast", to=b.onnx_dtype)
    if dft == "matmul":
        x = b.op("Slice", [x, b.i64("s0", [offset]), b.i64("s1", [offset + length]), b.i64("ax", [1])], "region")
    static = _static_from_frames(b, x, config, dft)
    b.op("Identity", [static], out=STATIC_OUTPUT)
    inputs = [helper.make_tensor_value_info(FRAMES_INPUT, TensorProto.FLOAT, ["k", config.n_fft])]
    outputs = [helper.make_tensor_value_info(STATIC_OUTPUT, b.onnx_dtype, ["k", config.n_static])]
    return _model(b, inputs, outputs, "frames -> static audio features (mouthpiece FeatureConfig)", config, compute_dtype)


def _check_options(compute_dtype: str, dft: str) -> None:
    if compute_dtype not in _ONNX_DTYPE:
        raise ModelError(f"compute_dtype must be 'float64' or 'float32', got {compute_dtype!r}")
    if dft not in ("matmul", "fft"):
        raise ModelError(f"dft must be 'matmul' or 'fft', got {dft!r}")


def model_bytes(model: onnx.ModelProto) -> bytes:
    return model.SerializeToString()


# -- running -------------------------------------------------------------------------------------
def make_session(model: bytes, *, intra_op_threads: int = 1, session_options=None):
    """An onnxruntime CPU session; single intra-op thread unless told otherwise."""
    import onnxruntime as ort

    if session_options is None:
        session_options = ort.SessionOptions()
        session_options.intra_op_num_threads = intra_op_threads
        session_options.inter_op_num_threads = 1
        session_options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        session_options.log_severity_level = 3
    try:
        return ort.InferenceSession(model, sess_options=session_options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise ModelError(f"onnxruntime cannot load the feature graph: {exc}") from exc


class OnnxFeatureExtractor:
    """Runs the offline feature graph with onnxruntime.

    Parameters
    ----------
    model : bytes | onnx.ModelProto | FeatureConfig
        A serialised graph (e.g. a bundle's ``features.onnx``), a model, or a config to build one from.
    config : FeatureConfig, optional
        The configuration the graph is declared for; needed for resampling when ``model`` is bytes
        (read from the graph's metadata when absent).
    intra_op_threads : int
        onnxruntime intra-op threads (default 1: one stream, one core).
    session_options : onnxruntime.SessionOptions, optional
        Overrides ``intra_op_threads``.
    """

    def __init__(
        self,
        model: bytes | onnx.ModelProto | FeatureConfig,
        *,
        config: FeatureConfig | None = None,
        compute_dtype: ComputeDtype = "float64",
        intra_op_threads: int = 1,
        session_options=None,
    ):
        if isinstance(model, FeatureConfig):
            config = model
            model = build_feature_graph(model, compute_dtype=compute_dtype)
        if isinstance(model, onnx.ModelProto):
            model = model.SerializeToString()
        if config is None:
            config = config_from_graph(model)
        self.config = config
        self.model_bytes = bytes(model)
        self.session = make_session(self.model_bytes, intra_op_threads=intra_op_threads, session_options=session_options)

    def __call__(self, y: np.ndarray, sr: int | None = None) -> np.ndarray:
        """Features ``(n_frames, n_features)`` float32 of ``y`` (int16 or float; resampled from ``sr``)."""
        from .reference import resample

        y = as_mono_float(y)
        if sr is not None:
            y = resample(y, sr, self.config.sr)
        if y.size < self.config.hop_length:
            raise AudioError(
                f"audio too short: {y.size} samples at {self.config.sr} Hz, need at least one hop ({self.config.hop_length})"
            )
        return self.session.run([FEATURES_OUTPUT], {PCM_INPUT: np.ascontiguousarray(y, dtype=np.float32)})[0]


def graph_metadata(model: bytes | onnx.ModelProto) -> Mapping[str, str]:
    if isinstance(model, (bytes, bytearray)):
        model = onnx.load_model_from_string(bytes(model))
    return {p.key: p.value for p in model.metadata_props}


def config_from_graph(model: bytes | onnx.ModelProto) -> FeatureConfig:
    """The FeatureConfig a graph declares in its metadata (``feature_config``)."""
    import json

    meta = graph_metadata(model)
    if "feature_config" not in meta:
        raise ModelError("the feature graph declares no feature_config in its metadata; pass config=")
    return FeatureConfig.from_dict(json.loads(meta["feature_config"]))
