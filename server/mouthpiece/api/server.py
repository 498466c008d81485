"""Running the service: `serve(settings)` (what `mouthpiece serve` calls) and `uvicorn_config`."""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from pydantic import ValidationError

from mouthpiece.api.app import create_app
from mouthpiece.api.logs import configure_logging
from mouthpiece.api.settings import Settings


def uvicorn_config(settings: Settings, **overrides):
    """The uvicorn configuration for ``settings`` (the app is built here, its state in the lifespan)."""
    import uvicorn

    options = dict(
        host=settings.host, port=settings.port, lifespan="on", log_config=None, access_log=False,
        # Frames a little above the limit still get a proper Error MESSAGE_TOO_LARGE (4008); far above it the
        # protocol layer closes with 1009 before the app sees them.
        ws_max_size=4 * settings.max_message_bytes, ws_ping_interval=20.0, ws_ping_timeout=20.0,
        timeout_graceful_shutdown=5, server_header=False,
    )
    options.update(overrides)
    return uvicorn.Config(create_app(settings), **options)


def serve(settings: Settings | None = None, **overrides) -> None:
    """Start the server in the foreground until SIGINT/SIGTERM. ``settings`` default: from the environment."""
    import uvicorn

    settings = settings or Settings()
    configure_logging(settings.log_level)
    server = uvicorn.Server(uvicorn_config(settings, **overrides))
    host = settings.host if settings.host not in ("0.0.0.0", "::") else "127.0.0.1"
    print(f"Mouthpiece serving on http://{host}:{settings.port}/  (API docs: /docs)", file=sys.stderr, flush=True)
    run_until_signalled(server)


def run_until_signalled(server) -> None:
    """``server.run()`` in the main thread; returns normally once SIGINT or SIGTERM has shut the server down.

    After a graceful shutdown uvicorn raises the signal that stopped it again, for a program embedding it. For the
    ``serve`` command that turned Ctrl-C into a KeyboardInterrupt traceback (not a JSON log line) and SIGTERM into
    death by signal (exit status 143) after a clean stop. While the server runs, both signals only ask it to stop.
    """

    def ask_to_stop(signum, frame) -> None:
        server.should_exit = True

    previous = {sig: signal.signal(sig, ask_to_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        server.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def settings_from_args(args: argparse.Namespace) -> Settings:
    """Settings from the environment, overridden by the options that were given."""
    overrides = {k: v for k, v in {
        "host": args.host, "port": args.port, "data_dir": args.data_dir,
        "default_model_dir": args.default_model, "dev_mode": True if args.dev else None,
        "log_level": args.log_level}.items() if v is not None}
    return Settings(**overrides)


def add_serve_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--host", help="interface to listen on (env MOUTHPIECE_HOST, default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="TCP port (env MOUTHPIECE_PORT, default 8000)")
    parser.add_argument("--data-dir", type=Path, help="where uploaded models are stored (env MOUTHPIECE_DATA_DIR)")
    parser.add_argument("--default-model", type=Path, help="default model bundle (file or directory)")
    parser.add_argument("--dev", action="store_true", help="development mode (allows an empty API token)")
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``mouthpiece serve [--host H] [--port P] [--data-dir D] [--default-model M] [--dev]``."""
    parser = add_serve_arguments(argparse.ArgumentParser(prog="mouthpiece serve", description=main.__doc__))
    args = parser.parse_args(argv)
    try:
        settings = settings_from_args(args)
    except ValidationError as exc:
        for err in exc.errors():
            where = ".".join(str(x) for x in err.get("loc", ())) or "settings"
            print(f"mouthpiece serve: refusing to start: {where}: {err['msg'].removeprefix('Value error, ')}",
                  file=sys.stderr)
        return 2
    serve(settings)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
