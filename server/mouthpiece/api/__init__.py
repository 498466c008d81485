"""The web layer: app factory, settings, REST model registry, WebSocket streaming.

``create_app(settings)`` builds the FastAPI app; ``serve(settings)`` runs it under uvicorn;
``main(argv)`` is ``mouthpiece serve``. Importing this package has no side effects.
"""

from mouthpiece.api.app import create_app
from mouthpiece.api.server import main, serve, uvicorn_config
from mouthpiece.api.settings import Settings

__all__ = ["Settings", "create_app", "main", "serve", "uvicorn_config"]
