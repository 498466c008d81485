"""The small exception tree shared by the whole package.

Every message names the bad value ("got 7 features, expected 8"), so that the CLI and the
API can show it to the user as it is.
"""


class MouthpieceError(Exception):
    """Base class of every error the package raises on purpose."""


class InputError(MouthpieceError, ValueError):
    """Input data (audio, FAP tracks, corpus files, arrays) is unusable."""


class AudioError(InputError):
    """Audio is unreadable, empty, or not finite."""


class ModelError(MouthpieceError, ValueError):
    """A model or model bundle is malformed or inconsistent."""


class NotFittedError(MouthpieceError, RuntimeError):
    """An estimator was used before ``fit``."""
