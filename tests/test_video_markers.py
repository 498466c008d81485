"""The paper's marker tracker on videos the test renders itself (known sub-pixel centres)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mouthpiece.errors import InputError
from mouthpiece.faps import fap_values
from mouthpiece.video.markers import MarkerConfig, assign_points, detect_markers, marker_fapu, track_markers
from mouthpiece.video.reader import iter_frames, probe, read_frames

W, H, FPS = 192, 144, 25
SS = 8  # supersampling factor of the renderer


def render(centres: np.ndarray, rng: np.random.Generator, *, radius: float = 4.5, specks: np.ndarray | None = None,
           noise: float = 4.0, blur: float = 0.8) -> np.ndarray:
    """A dark frame with bright discs at ``centres`` (x, y; pixel centres at integers), blurred and noisy.

    Drawn at SS x resolution with cv2.circle and sub-pixel ``shift``, then area-averaged down,
    so the disc centre in the output is exact to well under 0.01 px.
    """
    import cv2

    big = np.full((H * SS, W * SS), 18.0, np.float32)
    shift = 4
    def disc(c: np.ndarray, r: float, level: float) -> None:
        hi = (np.asarray(c) * SS + (SS - 1) / 2.0) * (1 << shift)
        cv2.circle(big, (int(round(hi[0])), int(round(hi[1]))), int(round(r * SS * (1 << shift))), level, -1,
                   lineType=cv2.LINE_AA, shift=shift)
    for c in centres:
        disc(c, radius, 230.0)
    for c in (specks if specks is not None else []):
        disc(c, 1.8, 230.0)
    small = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA)
    if blur > 0:
        small = cv2.GaussianBlur(small, (0, 0), blur)
    small = small + rng.normal(0.0, noise, small.shape)
    return np.clip(np.rint(small), 0, 255).astype(np.uint8)


def lip_motion(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 2) centres of 8.1, 8.2, 8.3, 8.4 with speech-like opening, sub-pixel positions."""
    t = np.arange(n) / FPS
    opening = 6.0 * (0.5 - 0.5 * np.cos(2 * np.pi * 1.7 * t)) + rng.uniform(0, 0.3, n)
    spread = 2.0 * np.sin(2 * np.pi * 0.9 * t)
    cx, cy = 96.3 + 3.0 * np.sin(2 * np.pi * 0.4 * t), 70.6 + 1.5 * np.cos(2 * np.pi * 0.3 * t)
    pts = np.empty((n, 4, 2))
    pts[:, 0] = np.column_stack([cx + 0.2 * spread, cy - 14.0 - 0.3 * opening])  # 8.1 top
    pts[:, 1] = np.column_stack([cx - 0.1 * spread, cy + 14.0 + opening])  # 8.2 bottom
    pts[:, 2] = np.column_stack([cx + 30.0 + spread, cy + 0.25 * opening])  # 8.3 image right
    pts[:, 3] = np.column_stack([cx - 30.0 - spread, cy + 0.2 * opening])  # 8.4 image left
    return pts


def scatter_specks(markers: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` speck centres at least 12 px from the markers and 8 px from each other (none merge)."""
    chosen: list[np.ndarray] = []
    while len(chosen) < count:
        c = rng.uniform([6, 6], [W - 6, H - 6])
        if all(np.linalg.norm(c - m) > 12.0 for m in markers) and all(np.linalg.norm(c - o) > 8.0 for o in chosen):
            chosen.append(c)
    return np.asarray(chosen)


def write_video(path: Path, frames: list[np.ndarray], codec: str = "libx264") -> None:
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=FPS)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuvj420p" if codec == "mjpeg" else "yuv420p"
        if codec == "libx264":
            stream.options = {"crf": "12", "preset": "veryfast"}
        for image in frames:
            frame = av.VideoFrame.from_ndarray(np.repeat(image[:, :, None], 3, axis=2), format="bgr24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def test_detect_markers_subpixel_on_a_single_frame(rng: np.random.Generator) -> None:
    truth = np.array([[96.37, 52.81], [95.12, 89.44], [128.73, 71.05], [61.58, 70.29]])
    centres = detect_markers(render(truth, rng))
    assert centres.shape == (4, 2)
    points = assign_points(centres)
    assert points is not None
    for name, expected in zip(("8.1", "8.2", "8.3", "8.4"), truth):
        assert np.linalg.norm(points[name] - expected) < 0.2, (name, points[name], expected)


def test_plain_ellipse_fit_is_within_half_a_pixel(rng: np.random.Generator) -> None:
    truth = np.array([[96.37, 52.81], [95.12, 89.44], [128.73, 71.05], [61.58, 70.29]])
    points = assign_points(detect_markers(render(truth, rng, noise=2.0), MarkerConfig(refine=False)))
    assert points is not None
    errors = [np.linalg.norm(points[n] - e) for n, e in zip(("8.1", "8.2", "8.3", "8.4"), truth)]
    assert max(errors) < 0.5, errors


def test_tracker_on_a_rendered_video_recovers_centres_within_half_a_pixel(tmp_path: Path, rng: np.random.Generator) -> None:
    n = 50
    truth = lip_motion(n, rng)
    specks = np.stack([scatter_specks(truth[k], 6, rng) for k in range(n)])  # noise blobs under the area threshold
    frames = [render(truth[k], rng, specks=specks[k]) for k in range(n)]
    path = tmp_path / "markers.mp4"
    write_video(path, frames)
    assert probe(path).fps == FPS
    tracks = track_markers(image for _, image in iter_frames(path, gray=True))
    assert {p: t.shape for p, t in tracks.items()} == {p: (n, 2) for p in ("8.1", "8.2", "8.3", "8.4")}
    errors = np.stack([np.linalg.norm(tracks[p] - truth[:, j], axis=1) for j, p in enumerate(("8.1", "8.2", "8.3", "8.4"))])
    assert np.all(np.isfinite(errors)), "a frame was lost"
    assert errors.max() < 0.5, f"max error {errors.max():.3f} px, mean {errors.mean():.3f}"
    # FAPs from the tracks follow the true motion.
    fapu = marker_fapu(tracks, 0)
    truth_tracks = {p: truth[:, j] for j, p in enumerate(("8.1", "8.2", "8.3", "8.4"))}
    got = fap_values(tracks, fapu)
    want = fap_values(truth_tracks, fapu)
    assert np.max(np.abs(got - want)) * fapu.mns < 0.7


def test_noise_blobs_below_the_area_threshold_are_ignored(rng: np.random.Generator) -> None:
    truth = np.array([[96.0, 52.0], [95.0, 90.0], [129.0, 71.0], [62.0, 70.0]])
    # specks outside the markers' extremes: counted, they would become 8.1/8.2/8.3/8.4
    specks = np.array([[96.0, 8.0], [96.0, 136.0], [8.0, 70.0], [184.0, 70.0], [40.0, 30.0]])
    image = render(truth, rng, specks=specks)
    assert len(detect_markers(image)) == 4
    points = assign_points(detect_markers(image))
    assert points is not None and np.linalg.norm(points["8.1"] - truth[0]) < 0.3
    # with no area threshold the specks win the extremal assignment
    assert len(detect_markers(image, MarkerConfig(min_area=0.0))) == 9


def test_frames_with_fewer_than_four_markers_are_nan(rng: np.random.Generator) -> None:
    truth = lip_motion(6, rng)
    frames = [render(truth[k] if k not in (2, 4) else truth[k][:3], rng) for k in range(6)]
    frames[5] = render(np.zeros((0, 2)), rng)
    tracks = track_markers(frames)
    lost = ~np.isfinite(tracks["8.1"][:, 0])
    assert lost.tolist() == [False, False, True, False, True, True]
    assert all(np.isnan(t[lost]).all() for t in tracks.values())


def test_assign_points_needs_four_distinct_extremes() -> None:
    assert assign_points(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])) is None
    # one candidate is both the top-most and the left-most: ambiguous
    assert assign_points(np.array([[0.0, 0.0], [5.0, 9.0], [9.0, 4.0], [4.0, 5.0]])) is None
    points = assign_points(np.array([[5.0, 0.0], [5.0, 9.0], [9.0, 4.0], [0.0, 5.0], [5.0, 5.0]]))
    assert points is not None and points["8.3"].tolist() == [9.0, 4.0] and points["8.4"].tolist() == [0.0, 5.0]


def test_marker_config_validation_names_the_bad_value() -> None:
    with pytest.raises(InputError, match="min_area must be >= 0, got -1"):
        MarkerConfig(min_area=-1)
    with pytest.raises(InputError, match="threshold"):
        MarkerConfig(threshold=300)
    with pytest.raises(InputError, match="frame must be uint8"):
        detect_markers(np.zeros((10, 10), np.float32))


def test_marker_fapu_refuses_a_lost_neutral_frame(rng: np.random.Generator) -> None:
    tracks = track_markers([render(np.zeros((0, 2)), rng), render(lip_motion(1, rng)[0], rng)])
    with pytest.raises(InputError, match="neutral frame 0 has no markers"):
        marker_fapu(tracks, 0)
    assert marker_fapu(tracks, 1).mw0 == pytest.approx(60.0, abs=1.0)


def test_reader_roundtrip_and_errors(tmp_path: Path, rng: np.random.Generator) -> None:
    frames = [render(lip_motion(1, rng)[0], rng) for _ in range(5)]
    write_video(tmp_path / "v.avi", frames, codec="mjpeg")
    got, times = read_frames(tmp_path / "v.avi", gray=True)
    assert got.shape == (5, H, W) and np.allclose(times, np.arange(5) / FPS)
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"this is not a video" * 100)
    with pytest.raises(InputError, match="cannot read video file"):
        probe(bad)
    with pytest.raises(InputError, match="not found"):
        probe(tmp_path / "missing.mp4")
