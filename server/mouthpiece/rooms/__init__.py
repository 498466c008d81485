"""The virtual classroom: rooms, fan-out to every participant, scale-out through Redis.

* :mod:`mouthpiece.rooms.hub` — rooms of one instance, per-receiver bounded queues, presence (pure asyncio).
* :mod:`mouthpiece.rooms.backend` — the fan-out backend by URL scheme: ``memory://`` or ``redis://``.
* :mod:`mouthpiece.rooms.cluster` — a hub joined to the other instances through a backend; survives outages.
* :mod:`mouthpiece.rooms.router` — ``/ws/classroom/{room}``; ``build_rooms_router(settings)`` for the app.

Importing this package has no side effects and does not import FastAPI (the router module does).
"""

from mouthpiece.rooms.backend import Backend, BackendUnavailable, MemoryBackend, MemoryBus, RedisBackend, backend_from_url
from mouthpiece.rooms.cluster import Cluster
from mouthpiece.rooms.hub import Hub, Member, ParticipantInfo, ReceiverQueue, RoomFullError, VoiceActivity, pump


def build_rooms_router(*args, **kwargs):
    """See :func:`mouthpiece.rooms.router.build_rooms_router` (imported lazily: it needs FastAPI)."""
    from mouthpiece.rooms.router import build_rooms_router as build

    return build(*args, **kwargs)


__all__ = ["Backend", "BackendUnavailable", "Cluster", "Hub", "Member", "MemoryBackend", "MemoryBus",
           "ParticipantInfo", "ReceiverQueue", "RedisBackend", "RoomFullError", "VoiceActivity",
           "backend_from_url", "build_rooms_router", "pump"]
