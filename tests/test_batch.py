"""StreamBatch: every stream's output equals its own StreamSession, whatever the interleaving."""

from __future__ import annotations

import numpy as np
import pytest

from corpus_factory import make_synthesis_model, make_utterance
from mouthpiece.errors import AudioError, InputError
from mouthpiece.synth import StreamSession
from mouthpiece.synth.batch import StreamBatch


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return make_synthesis_model(tmp_path_factory.mktemp("batch"), "batch-test")


@pytest.fixture(scope="module")
def utterances():
    rng = np.random.default_rng(23)
    return [make_utterance(rng, seconds=s)[0] for s in (1.3, 0.7, 1.9, 1.1, 0.45)]


def chunking(rng, n, low, high):
    sizes, total = [], 0
    while total < n:
        sizes.append(int(rng.integers(low, high)))
        total += sizes[-1]
    return sizes


def session_output(model, audio, chunks, **options):
    session = StreamSession(model, backend="numpy", **options)
    blocks, start = [], 0
    for size in chunks:
        blocks.append(session.push(audio[start : start + size]))
        start += size
    blocks.append(session.flush())
    return blocks


def concat(blocks):
    values = np.vstack([b.values for b in blocks])
    stamps = np.concatenate([b.sample_index for b in blocks])
    return values, stamps


def check_numbering(blocks):
    count = 0
    for b in blocks:
        assert b.first_index == count
        assert len(b.sample_index) == len(b.values)
        count += len(b)


def run_batch(batch, streams, start_tick, stop_tick=None, remove_at=None):
    """Interleaved ticks: stream k starts at tick start_tick[k], pushes one chunk per tick (or
    none when its chunk list has a 0), and is flushed after its last chunk (or removed at
    remove_at[k])."""
    blocks = {k: [] for k in streams}
    ids, cursor, pos = {}, {k: 0 for k in streams}, {k: 0 for k in streams}
    remove_at = remove_at or {}
    tick = 0
    while True:
        for k, (audio, chunks) in streams.items():
            if tick == start_tick[k]:
                ids[k] = batch.add()
            if k in ids and tick == remove_at.get(k):
                batch.remove(ids.pop(k))
                continue
            if k in ids and cursor[k] < len(chunks):
                size = chunks[cursor[k]]
                batch.push(ids[k], audio[pos[k] : pos[k] + size])
                pos[k] += size
                cursor[k] += 1
        out = batch.tick()
        assert set(out) == set(ids.values())
        for k, sid in list(ids.items()):
            blocks[k].append(out[sid])
            if cursor[k] == len(streams[k][1]):
                blocks[k].append(batch.flush(ids.pop(k)))
        tick += 1
        if not ids and tick > max(start_tick.values()):
            return blocks


@pytest.mark.parametrize(
    "options",
    [
        {"method": "viterbi", "lag_frames": 4, "sigma_frames": 2.0},
        {"method": "posterior", "lag_frames": 3, "sigma_frames": 2.0},
        {"method": "viterbi", "lag_frames": 0, "sigma_frames": 0.0},
        {"method": "posterior", "lag_frames": 0, "sigma_frames": 1.0},
        {"method": "posterior", "lag_frames": 12, "sigma_frames": 2.0, "output_rate": 25},
        {"method": "viterbi", "lag_frames": 7, "sigma_frames": 1.5, "output_rate": 50},
    ],
)
def test_each_stream_equals_its_own_session(model, utterances, options):
    rng = np.random.default_rng(5)
    bounds = [(320, 321), (1, 900), (100, 4000), (160, 161), (50, 700)]
    streams = {}
    for k, (audio, (low, high)) in enumerate(zip(utterances, bounds)):
        chunks = []
        for c in chunking(rng, len(audio), low, high):
            chunks += [0] * int(rng.random() < 0.15) + [c]  # some ticks without audio for a stream
        streams[k] = (audio, chunks)
    # capacity 2: slots grow mid-run; a ring of 8192 samples wraps several times per stream
    batch = StreamBatch(model, backend="numpy", capacity=2, max_pending_samples=4100, **options)
    blocks = run_batch(batch, streams, start_tick={0: 0, 1: 0, 2: 3, 3: 10, 4: 25})
    for k, (audio, chunks) in streams.items():
        reference = session_output(model, audio, [c for c in chunks if c], **options)
        ref_values, ref_stamps = concat(reference)
        values, stamps = concat(blocks[k])
        check_numbering(blocks[k])
        assert values.shape == ref_values.shape, k
        np.testing.assert_allclose(values, ref_values, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(stamps, ref_stamps)
    assert len(batch) == 0


def test_viterbi_states_are_identical_without_smoothing(model, utterances):
    # sigma 0: each output frame is E[v | a_t, state_t], so equal values to 1e-9 mean equal states
    audio = utterances[2]
    options = {"method": "viterbi", "lag_frames": 2, "sigma_frames": 0.0}
    batch = StreamBatch(model, **options)
    sid = batch.add()
    blocks = []
    for start in range(0, len(audio), 320):
        batch.push(sid, audio[start : start + 320])
        blocks.append(batch.tick()[sid])
    blocks.append(batch.flush(sid))
    values, _ = concat(blocks)
    ref, _ = concat(session_output(model, audio, [320] * (len(audio) // 320 + 1), **options))
    np.testing.assert_allclose(values, ref, rtol=0, atol=1e-9)


def test_removed_stream_does_not_disturb_others(model, utterances):
    rng = np.random.default_rng(9)
    options = {"method": "posterior", "lag_frames": 3, "sigma_frames": 2.0}
    streams = {k: (audio, chunking(rng, len(audio), 200, 700)) for k, audio in enumerate(utterances[:3])}
    batch = StreamBatch(model, **options)
    blocks = run_batch(batch, streams, start_tick={0: 0, 1: 0, 2: 1}, remove_at={1: 4})
    for k in (0, 2):
        audio, chunks = streams[k]
        ref, _ = concat(session_output(model, audio, chunks, **options))
        np.testing.assert_allclose(concat(blocks[k])[0], ref, rtol=0, atol=1e-6)
    # a slot freed by a removal is reused by a new stream from a clean state
    sid = batch.add()
    audio = utterances[4]
    batch.push(sid, audio)
    values, _ = concat([batch.tick()[sid], batch.flush(sid)])
    ref, _ = concat(session_output(model, audio, [len(audio)], **options))
    np.testing.assert_allclose(values, ref, rtol=0, atol=1e-6)


def test_onnx_backend_matches_numpy(model, utterances):
    audio = utterances[0]
    out = {}
    for backend in ("numpy", "onnx"):
        batch = StreamBatch(model, backend=backend, method="posterior", lag_frames=3)
        sid = batch.add()
        blocks = []
        for start in range(0, len(audio), 320):
            batch.push(sid, audio[start : start + 320])
            blocks.append(batch.tick()[sid])
        blocks.append(batch.flush(sid))
        out[backend] = concat(blocks)[0]
    np.testing.assert_allclose(out["onnx"], out["numpy"], atol=1e-6)


def test_int16_input_and_empty_pushes(model, utterances):
    audio = utterances[1]
    pcm = (audio * 32767).astype(np.int16)
    batch = StreamBatch(model)
    a, b = batch.add(), batch.add()
    batch.push(a, pcm)
    batch.push(b, pcm.astype(np.float32) / 32768.0)
    batch.push(b, np.empty(0, np.float32))
    out = batch.tick()
    np.testing.assert_allclose(out[a].values, out[b].values, atol=1e-9)
    empty = batch.flush(batch.add())
    assert len(empty) == 0 and empty.values.shape == (0, 4)


def test_latency_matches_session(model):
    assert StreamBatch(model, lag_frames=4, sigma_frames=2.0).latency_samples == StreamSession(
        model, lag_frames=4, sigma_frames=2.0
    ).latency_samples


def test_errors(model, utterances):
    batch = StreamBatch(model, max_pending_samples=4000)
    sid = batch.add()
    with pytest.raises(InputError, match="call tick"):
        batch.push(sid, np.zeros(9000, np.float32))
    with pytest.raises(AudioError):
        batch.push(sid, np.array([np.nan], np.float32))
    batch.push(sid, utterances[0][:1600])
    batch.flush(sid)
    with pytest.raises(InputError, match="unknown or ended stream"):
        batch.push(sid, utterances[0][:160])
    with pytest.raises(InputError, match="unknown or ended stream"):
        batch.remove(12345)
    for kwargs, message in [
        ({"method": "beam"}, "decoder method"),
        ({"lag_frames": -1}, "lag_frames must be >= 0"),
        ({"output_rate": 30}, "must divide the feature rate 100"),
        ({"backend": "gpu"}, "feature backend"),
    ]:
        with pytest.raises(InputError, match=message):
            StreamBatch(model, **kwargs)


def test_ticking_only_pushed_streams_gives_the_same_frames(model, utterances):
    """The engine's ``tick(pushed_only=True)``: streams that received nothing in a tick are skipped (no block),
    and every stream's frames are the same as with full ticks, with pushes on irregular ticks."""
    rng = np.random.default_rng(11)
    full, lean = StreamBatch(model), StreamBatch(model)
    ids = [(full.add(), lean.add()) for _ in range(4)]
    pos = [0] * len(ids)
    got_full = {i: [] for i in range(len(ids))}
    got_lean = {i: [] for i in range(len(ids))}
    for _ in range(60):
        pushed = set()
        for i, (a, b) in enumerate(ids):
            audio = utterances[i % len(utterances)]
            if rng.random() < 0.4 and pos[i] < len(audio):  # this stream sends in this tick
                size = int(rng.integers(80, 1200))
                full.push(a, audio[pos[i]:pos[i] + size])
                lean.push(b, audio[pos[i]:pos[i] + size])
                pos[i] += size
                pushed.add(i)
        out_full, out_lean = full.tick(), lean.tick(pushed_only=True)
        assert set(out_lean) == {ids[i][1] for i in pushed}
        for i, (a, b) in enumerate(ids):
            got_full[i].append(out_full[a])
            if b in out_lean:
                got_lean[i].append(out_lean[b])
    for i, (a, b) in enumerate(ids):
        got_full[i].append(full.flush(a))
        got_lean[i].append(lean.flush(b))
        values_full, stamps_full = concat(got_full[i])
        values_lean, stamps_lean = concat(got_lean[i])
        assert len(values_full) > 20
        np.testing.assert_array_equal(stamps_lean, stamps_full)
        np.testing.assert_allclose(values_lean, values_full, rtol=0, atol=1e-9)  # BLAS over fewer rows
