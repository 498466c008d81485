"""Start-up warm-up: the first client waits for nothing, and the garbage collector leaves the start-up heap alone.

Two costs would otherwise land on live streams:

* **First use.** Preparing a model (``SynthesisModel.from_bundle``), its ONNX feature session, and the numba
  kernels of the decoders (compiled, or loaded from numba's cache) happen when a stream first needs them: the
  first client's first frames are late by that much (seconds on a fresh install). :func:`warm_up` runs one
  second of quiet noise through the default model on both engines' paths before the server reports ready.
* **Full garbage collections.** After start-up the process holds a large heap of long-lived objects (numpy,
  scipy, numba, onnxruntime, librosa, FastAPI). CPython's generation-2 collections walk all of it (35-130 ms
  each, measured with gc callbacks), with every stream of the process stalled meanwhile: one 124 ms collection
  fell inside a 40 s level of benchmarks/ws_load.py at 200 streams without the freeze, none with it.
  :func:`freeze_heap` collects once and moves everything that survived into the permanent generation
  (``gc.freeze``), so later collections visit only objects made while serving.
"""

from __future__ import annotations

import gc
import logging
import time

import numpy as np

log = logging.getLogger("mouthpiece.api.warmup")


def quiet_noise(n_samples: int, seed: int = 0) -> np.ndarray:
    """Low-level noise as int16: exercises every path of the feature extractor and decoder like speech does."""
    rng = np.random.default_rng(seed)
    return np.clip(np.rint(rng.normal(0.0, 300.0, n_samples)), -32768, 32767).astype(np.int16)


def exercise_model(model, *, output_rate: float = 25.0, seconds: float = 1.0, batch: bool = True) -> int:
    """Run ``seconds`` of quiet noise through ``model`` as the live engines do (``StreamSession``, and a
    ``StreamBatch`` when ``batch``); returns the number of FAP frames produced (blocking)."""
    from mouthpiece.errors import InputError
    from mouthpiece.synth.batch import StreamBatch
    from mouthpiece.synth.stream import StreamSession

    rate = int(model.feature_config.sr)
    pcm = quiet_noise(int(seconds * rate))
    chunk = max(1, int(0.04 * rate))
    session = StreamSession(model, input_rate=rate, output_rate=output_rate)
    frames = sum(len(session.push(pcm[o:o + chunk])) for o in range(0, len(pcm), chunk))
    frames += len(session.flush())
    if batch:
        try:
            streams = StreamBatch(model, output_rate=output_rate, backend="numpy")
        except InputError:
            return frames  # a model the batch refuses runs on StreamSession (already exercised)
        sid = streams.add()
        for o in range(0, len(pcm), chunk):
            streams.push(sid, pcm[o:o + chunk])
            frames += sum(len(b) for b in streams.tick(pushed_only=True).values())
        frames += len(streams.flush(sid))
    return frames


def freeze_heap() -> int:
    """Collect, then exempt every surviving object from later collections; returns how many were frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


async def warm_up(registry, *, batch: bool) -> None:
    """Prepare the default model and exercise it off the event loop, then freeze the start-up heap."""
    import asyncio

    started = time.perf_counter()
    fields: dict = {}
    if registry.default_id is not None:
        model = await registry.get_synthesis_model(registry.default_id)
        fields["frames"] = await asyncio.to_thread(exercise_model, model, batch=batch)
        fields["model"] = registry.default_id
    fields["frozen_objects"] = freeze_heap()
    fields["seconds"] = round(time.perf_counter() - started, 2)
    log.info("warmed up", extra={"fields": fields})
