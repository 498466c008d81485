"""Video and articulography -> feature points -> FAPs -> a training corpus.

Modules (imported on use; nothing heavy happens at import):

* ``reader`` -- frames and audio track of a video file (PyAV).
* ``markers`` -- the paper's bright-marker tracker (section 3.2).
* ``mediapipe_tracker`` -- markerless MediaPipe face mesh (runs in ``.venv-capture``), head motion removed.
* ``ema`` -- Haskins / MOCHA lip coils as marker ground truth.
* ``corpus`` -- ``build_corpus`` and the ``mouthpiece corpus build`` command.
"""
