"""Start-up warm-up (mouthpiece.api.warmup) and the event-loop lag monitor (mouthpiece.api.looplag)."""

from __future__ import annotations

import asyncio
import gc
import time

import httpx
import numpy as np
import pytest

from mouthpiece.api.looplag import LoopLagMonitor, lag_summary
from mouthpiece.api.registry import Registry
from mouthpiece.api.warmup import exercise_model, freeze_heap, quiet_noise, warm_up
from api_support import LiveServer, cached_bundle, make_settings

pytestmark = pytest.mark.timeout(120)


def test_quiet_noise_is_reproducible_low_level_pcm16():
    a, b = quiet_noise(16000), quiet_noise(16000)
    assert a.dtype == np.int16 and np.array_equal(a, b)
    assert 100 < np.abs(a.astype(float)).mean() < 1000  # audible to the features, far below full scale


def test_exercise_model_runs_both_engines_paths():
    from mouthpiece.bundle import load_bundle
    from mouthpiece.synth.model import SynthesisModel

    model = SynthesisModel.from_bundle(load_bundle(cached_bundle("default-test", seed=1)))
    session_only = exercise_model(model, batch=False)
    both = exercise_model(model, batch=True)
    assert session_only >= 20  # one second at 25 fps, the flush included
    assert both == 2 * session_only  # the batch path gives the session path's frames again


def test_freeze_heap_exempts_what_survives_from_later_collections():
    survivor = [object() for _ in range(1000)]
    try:
        frozen = freeze_heap()
        assert frozen >= len(survivor) and gc.get_freeze_count() == frozen
    finally:
        gc.unfreeze()


def test_warm_up_prepares_the_default_model_before_any_client(tmp_path):
    async def main():
        registry = Registry(tmp_path / "models", max_bytes=1 << 24, max_uncompressed=1 << 26)
        await registry.register_default(cached_bundle("default-test", seed=1))
        await registry.start()
        assert registry._entries["default-test"].model is None
        await warm_up(registry, batch=True)
        return registry

    try:
        registry = asyncio.run(main())
        assert registry._entries["default-test"].model is not None  # the first client finds it prepared
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()


def test_lag_ring_keeps_the_newest_samples_in_order():
    mon = LoopLagMonitor(period_s=0.01, window=4)
    for lag in (0.001, 0.002, 0.003, 0.004, 0.005, 0.006):
        mon.record(lag)
    assert np.allclose(mon.samples(), [0.003, 0.004, 0.005, 0.006])
    mon.record(-1.0)  # a timer never fires early; clock noise is clipped to 0
    assert mon.samples()[-1] == 0.0
    assert lag_summary(np.array([])) == {"p50": 0.0, "p99": 0.0, "max": 0.0, "n": 0}
    s = lag_summary(np.r_[np.zeros(99), 0.5])
    assert s["max"] == 500.0 and s["p50"] == 0.0 and s["n"] == 100
    with pytest.raises(ValueError):
        LoopLagMonitor(period_s=0)


def test_monitor_sees_a_blocked_loop():
    async def main():
        mon = LoopLagMonitor(period_s=0.005, window=1000)
        mon.start()
        await asyncio.sleep(0.1)
        time.sleep(0.2)  # a callback that hogs the loop
        await asyncio.sleep(0.1)
        await mon.stop()
        return mon.summary()

    s = asyncio.run(main())
    assert s["n"] >= 10
    assert s["max"] >= 150.0  # the 200 ms hog, seen by the sleep that was due during it
    assert s["p50"] < 20.0


def test_healthz_reports_loop_lag(tmp_path):
    settings = make_settings(tmp_path, default_model_dir=cached_bundle("default-test", seed=1))
    try:
        with LiveServer(settings) as srv, httpx.Client(base_url=srv.http, timeout=30) as c:
            time.sleep(0.3)
            lag = c.get("/healthz").json()["loop_lag_ms"]
    finally:
        gc.unfreeze()  # the in-process server froze this test process's heap
    assert set(lag) == {"p50", "p99", "max", "n"} and lag["n"] >= 10
    assert 0.0 <= lag["p50"] <= lag["p99"] <= lag["max"]
