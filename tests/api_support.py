"""Helpers for the server tests (test_api*.py, test_ws*.py): a small real bundle and a real uvicorn server.

No tests here. The bundle is a real JointHMM fitted on real speech (arctic_a0009 from ../shared/data, or a
generated voiced signal on a machine without it) with FAP tracks made up from its energy, written with
``write_bundle``; it is built once per test session and cached.
"""

from __future__ import annotations

import shutil
import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from mouthpiece.api.server import uvicorn_config
from mouthpiece.api.settings import Settings

REPO = Path(__file__).resolve().parents[1]
SPEECH = REPO.parent / "shared" / "data" / "speech" / "english"
TOKEN = "test-token-0123456789abcdef"
FAPS = (51, 52, 59, 60)
_CACHE: dict[tuple, Path] = {}
_CACHE_DIR: list[Path] = []


def speech_samples(name: str = "arctic_a0009.wav", sr: int = 16000) -> np.ndarray:
    """Real speech (float32 mono at ``sr``) if ../shared/data is present, else a generated voiced signal."""
    path = SPEECH / name
    if path.is_file():
        from mouthpiece.features import load_audio, resample

        y, file_sr = load_audio(path)
        if file_sr != sr:
            y = resample(y, file_sr, sr)
        return np.asarray(y, dtype=np.float32)
    rng = np.random.default_rng(7)
    t = np.arange(int(2.5 * sr)) / sr
    envelope = np.clip(np.sin(2 * np.pi * 2.3 * t), 0, None) ** 2
    voiced = sum(np.sin(2 * np.pi * f * t) / k for k, f in enumerate((140, 280, 420, 700, 1100), 1))
    return (0.2 * envelope * voiced + 0.003 * rng.standard_normal(t.size)).astype(np.float32)


def build_bundle(path: Path, *, model_id: str = "test-model", name: str = "Test model", seed: int = 0,
                 n_states: int = 4, lag_frames: int = 4) -> Path:
    """Fit a small JointHMM on speech + made-up FAPs and write a real bundle to ``path``."""
    from mouthpiece.bundle import write_bundle
    from mouthpiece.features import FeatureConfig, mfcc
    from mouthpiece.hmm import JointHMM

    config = FeatureConfig.paper()
    y = speech_samples()
    audio = mfcc(y, config.sr, config).astype(np.float64)
    rng = np.random.default_rng(seed)
    energy = (audio[:, 0] - audio[:, 0].mean()) / (audio[:, 0].std() + 1e-9)
    opening = np.convolve(energy, np.ones(5) / 5, mode="same")
    faps = np.stack([-40 * opening, 60 * opening, 10 * opening + 5 * audio[:, 1] / (audio[:, 1].std() + 1e-9),
                     10 * opening - 5 * audio[:, 2] / (audio[:, 2].std() + 1e-9)], axis=1)
    faps += rng.normal(0, 2.0, faps.shape)
    X = np.hstack([audio, faps])
    hmm = JointHMM(n_states=n_states, n_iter=8, random_state=seed).fit(X)
    return write_bundle(path, hmm=hmm, feature_config=config, fap_ids=list(FAPS), n_audio=config.n_features,
                        name=name, model_id=model_id, decoder={"method": "viterbi", "lag_frames": lag_frames},
                        smoothing={"sigma_frames": 1.5}, training={"corpus": "test", "utterances": 1})


def cached_bundle(model_id: str = "test-model", *, name: str | None = None, seed: int = 0) -> Path:
    """A bundle file built once per process for (model_id, seed); read-only for the tests."""
    key = (model_id, name, seed)
    if key not in _CACHE:
        if not _CACHE_DIR:
            _CACHE_DIR.append(Path(tempfile.mkdtemp(prefix="mouthpiece-test-bundles-")))
        # one file per key: bundles of one id and seed but other names must not overwrite each other
        _CACHE[key] = build_bundle(_CACHE_DIR[0] / f"{model_id}-{seed}-{len(_CACHE)}.mpb", model_id=model_id,
                                   name=name or f"Test model {model_id}", seed=seed)
    return _CACHE[key]


def cleanup_cache() -> None:
    for d in _CACHE_DIR:
        shutil.rmtree(d, ignore_errors=True)
    _CACHE_DIR.clear()
    _CACHE.clear()


class LiveServer:
    """A real uvicorn server for ``settings`` on a free loopback port, in a background thread."""

    def __init__(self, settings: Settings, *, sndbuf: int | None = None, rcvbuf: int | None = None,
                 **uvicorn_overrides) -> None:
        import uvicorn

        self.settings = settings
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if sndbuf is not None:  # accepted sockets inherit it: a small kernel send buffer (no autotuning)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, sndbuf)
        if rcvbuf is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.server = uvicorn.Server(uvicorn_config(settings, host="127.0.0.1", port=self.port,
                                                    **uvicorn_overrides))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True,
                                       name=f"uvicorn-{self.port}")

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def start(self, timeout: float = 60.0) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started:
            if not self.thread.is_alive():
                raise RuntimeError("the server thread died during start-up (see the log above)")
            if time.monotonic() > deadline:
                raise TimeoutError(f"server on port {self.port} did not start within {timeout} s")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=15)
        self.sock.close()

    def __enter__(self) -> LiveServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def make_settings(data_dir: Path, **kw) -> Settings:
    base = dict(data_dir=data_dir, api_token=TOKEN, default_model_dir=None, client_dist_dir=None,
                log_level="warning")
    base.update(kw)
    return Settings(**base)


def auth(token: str = TOKEN) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}
