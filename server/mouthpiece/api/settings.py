"""`Settings`: the one configuration object of the server (pydantic-settings, env prefix ``MOUTHPIECE_``).

Every limit the server enforces comes from here; the app factory receives one instance and passes it
down through the lifespan. Nothing reads the environment anywhere else.

The server refuses to start outside development mode with an empty or well-known API token: uploads and
deletions of models would otherwise be open to anyone who can reach the port.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from mouthpiece.wire.codec import MAX_AUDIO_CHUNK_SAMPLES, MAX_MESSAGE_BYTES

_REPO = Path(__file__).resolve().parents[3]

# Tokens that appear in examples and templates; a server started with one of them is not protected.
UNSAFE_TOKENS = frozenset({"", "changeme", "change-me", "changethis", "secret", "token", "password", "mouthpiece",
                           "dev", "test", "admin"})
MIN_TOKEN_CHARS = 16


class Settings(BaseSettings):
    """Server configuration. Each field can be set by the environment variable ``MOUTHPIECE_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix="MOUTHPIECE_", extra="forbid", validate_default=True)

    data_dir: Path = Field(Path("data"), description="where uploaded models are stored (data_dir/models/{id}/)")
    api_token: SecretStr = Field(SecretStr(""), description="bearer token for uploading and deleting models")
    dev_mode: bool = Field(False, description="development mode: allows an empty token (write routes open)")
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    max_upload_bytes: int = Field(64 << 20, ge=1024, description="largest bundle upload (bytes on the wire)")
    max_bundle_uncompressed_bytes: int = Field(256 << 20, ge=1024,
                                               description="largest total size of a bundle's members")
    max_sessions: int = Field(1000, ge=1, description="concurrent WebSocket sessions per process")
    idle_timeout_s: float = Field(30.0, gt=0, description="close a WebSocket that sends nothing for this long")
    max_message_bytes: int = Field(MAX_MESSAGE_BYTES, ge=64, le=MAX_MESSAGE_BYTES,
                                   description="largest WebSocket message accepted from a client")
    max_audio_chunk_samples: int = Field(MAX_AUDIO_CHUNK_SAMPLES, ge=1, le=MAX_AUDIO_CHUNK_SAMPLES)
    send_queue_frames: int = Field(256, ge=1, description="WebSocket messages queued for a client before it "
                                                          "counts as too slow and is disconnected")
    send_timeout_s: float = Field(5.0, gt=0, description="how long a full send queue may stay full before the "
                                                          "client counts as too slow")
    fap_batch_ms: float = Field(0.0, ge=0, le=1000, description="hold FAP frames until this much is ready and send "
                                "them in one message: fewer bytes and messages per second (200 ms: under 1 "
                                "kbit/s for 4 FAPs at 25 fps) for up to this much more latency; 0 = at once")
    error_send_timeout_s: float = Field(5.0, gt=0, description="how long the server tries to deliver a final "
                                        "Error and the close frame to a client that does not read, before "
                                        "dropping the connection")
    end_grace_s: float = Field(0.25, ge=0, description="after End, how long a client's stray messages are "
                                                       "still read (and answered with an error)")
    engine: Literal["batch", "session"] = Field(
        "batch", description="/ws/synthesize streams: 'batch' = one StreamBatch per model ticked every tick_ms "
                             "(models it refuses fall back per connection), 'session' = one StreamSession each")
    tick_ms: float = Field(5.0, gt=0, le=1000, description="batch engine: milliseconds between two ticks "
                                                             "(adds up to this much latency)")
    warm_up: bool = Field(True, description="before reporting ready: exercise the default model (model, ONNX and "
                          "numba kernels loaded, so the first client waits for none of it) and freeze the "
                          "start-up heap out of the garbage collector (mouthpiece.api.warmup)")
    loop_lag_window_s: float = Field(60.0, gt=0, le=3600, description="/healthz reports the event loop's "
                                     "wake-up lateness (p50/p99/max) over this many seconds")
    redis_url: str | None = Field(None, description="Redis for rooms that span several server instances; None = in-process")
    default_model_dir: Path | None = Field(_REPO / "models" / "default",
                                           description="bundle (file or directory) registered as the default")
    client_dist_dir: Path | None = Field(_REPO / "client" / "dist", description="built browser client")
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    access_log: bool = True

    @model_validator(mode="after")
    def _refuse_unsafe_token(self) -> Settings:
        token = self.api_token.get_secret_value()
        if self.dev_mode:
            return self
        if token.strip().lower() in UNSAFE_TOKENS:
            what = "empty" if not token else f"the well-known value {token!r}"
            raise ValueError(
                f"MOUTHPIECE_API_TOKEN is {what}: anyone could upload or delete models. Set "
                f"MOUTHPIECE_API_TOKEN to a random secret of at least {MIN_TOKEN_CHARS} characters "
                f"(e.g. `python -c 'import secrets; print(secrets.token_urlsafe(32))'`), or set "
                f"MOUTHPIECE_DEV_MODE=1 for local development")
        if len(token) < MIN_TOKEN_CHARS:
            raise ValueError(f"MOUTHPIECE_API_TOKEN has {len(token)} characters; outside dev mode it needs at "
                             f"least {MIN_TOKEN_CHARS} (or set MOUTHPIECE_DEV_MODE=1 for local development)")
        return self

    @property
    def token_required(self) -> bool:
        """False only in dev mode with no token: then write routes are open (logged at start-up)."""
        return bool(self.api_token.get_secret_value())

    @property
    def models_dir(self) -> Path:
        return self.data_dir / "models"
