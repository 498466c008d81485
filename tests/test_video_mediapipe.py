"""Markerless tracking: head-motion removal, FAPU, neutral choice, gap filling; MediaPipe on a real clip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mouthpiece.errors import InputError
from mouthpiece.video.mediapipe_tracker import (
    LANDMARK_POINTS,
    MARKERLESS_FAPS,
    N_LANDMARKS,
    NOSE_BASE,
    LandmarkTrack,
    align_to_reference,
    capture_available,
    choose_neutral,
    fill_short_gaps,
    landmarks_to_faps,
    run_worker,
    similarity_transform,
)

FPS = 25.0


def rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return rz @ rx @ ry


def synthetic_face(rng: np.random.Generator, n_frames: int) -> np.ndarray:
    """(n, 468, 3) landmarks in pixels, frontal, y down: a rigid face whose lips and jaw move."""
    base = rng.uniform([-60, -80, -30], [60, 80, 10], size=(N_LANDMARKS, 3))
    base[33], base[263] = (-40, -30, 0), (40, -30, 0)  # eyes level
    base[NOSE_BASE] = (0, 20, -15)
    base[LANDMARK_POINTS["8.1"]], base[LANDMARK_POINTS["8.2"]] = (0, 42, -10), (0, 58, -10)
    base[LANDMARK_POINTS["8.3"]], base[LANDMARK_POINTS["8.4"]] = (25, 50, -5), (-25, 50, -5)
    base[LANDMARK_POINTS["2.2"]], base[LANDMARK_POINTS["2.3"]] = (0, 47, -8), (0, 53, -8)
    base[LANDMARK_POINTS["2.1"]] = (0, 90, -5)
    t = np.arange(n_frames) / FPS
    opening = 8.0 * np.clip(np.sin(2 * np.pi * 1.3 * t), 0, None)
    faces = np.repeat(base[None], n_frames, axis=0)
    for name, gain in (("8.1", -0.3), ("2.2", -0.25), ("8.2", 1.0), ("2.3", 0.9), ("2.1", 1.2)):
        faces[:, LANDMARK_POINTS[name], 1] += gain * opening
    faces[:, LANDMARK_POINTS["8.3"], 0] += 0.2 * opening
    faces[:, LANDMARK_POINTS["8.4"], 0] -= 0.2 * opening
    faces[:, LANDMARK_POINTS["8.3"], 1] += 0.3 * opening
    faces[:, LANDMARK_POINTS["8.4"], 1] += 0.25 * opening
    return faces + np.array([180.0, 150.0, 0.0])


def move_head(faces: np.ndarray, rng: np.random.Generator, *, reference_in_plane: bool = True) -> np.ndarray:
    """Random similarity per frame: 3-D rotation up to ~25 deg, scale 0.7-1.3, translation.
    The reference frame (0) only gets in-plane roll, scale and translation."""
    out = np.empty_like(faces)
    centre = faces[0].mean(axis=0)
    for k, face in enumerate(faces):
        yaw, pitch, roll = rng.uniform(-0.45, 0.45, 3)
        if k == 0 and reference_in_plane:
            yaw = pitch = 0.0
        s, t = rng.uniform(0.7, 1.3), rng.uniform(-40, 40, 3)
        out[k] = s * (face - centre) @ rotation(yaw, pitch, roll).T + centre + t
    return out


def test_similarity_transform_recovers_a_known_pose(rng: np.random.Generator) -> None:
    x = rng.normal(size=(30, 3))
    r = rotation(0.3, -0.2, 0.5)
    y = 1.7 * x @ r.T + np.array([3.0, -1.0, 2.0])
    s, r_hat, t = similarity_transform(x, y)
    assert s == pytest.approx(1.7) and np.allclose(r_hat, r) and np.allclose(t, [3.0, -1.0, 2.0])


def test_head_motion_does_not_change_the_faps(rng: np.random.Generator) -> None:
    faces = synthetic_face(rng, 60)
    still = landmarks_to_faps(LandmarkTrack(faces, np.arange(60) / FPS, FPS, 360, 288))
    moved = landmarks_to_faps(LandmarkTrack(move_head(faces, rng), np.arange(60) / FPS, FPS, 360, 288))
    assert still.fap_ids == MARKERLESS_FAPS
    assert np.ptp(still.faps[:, 1]) > 100  # the lips really move
    np.testing.assert_allclose(moved.faps, still.faps, atol=1e-6)
    assert moved.fapu.mns0 / moved.fapu.mw0 == pytest.approx(still.fapu.mns0 / still.fapu.mw0)


def test_without_alignment_head_motion_would_swamp_the_lips(rng: np.random.Generator) -> None:
    from mouthpiece.faps import fap_values

    faces = synthetic_face(rng, 60)
    still = landmarks_to_faps(LandmarkTrack(faces, np.arange(60) / FPS, FPS, 360, 288))
    moved = move_head(faces, rng)
    raw_points = {name: moved[:, i, :2] for name, i in LANDMARK_POINTS.items()}
    raw = fap_values(raw_points, still.fapu, list(MARKERLESS_FAPS))
    assert np.abs(raw - still.faps).max() > 300  # the test's head motion is large ...
    aligned = landmarks_to_faps(LandmarkTrack(moved, np.arange(60) / FPS, FPS, 360, 288))
    assert np.abs(aligned.faps - still.faps).max() < 1e-6  # ... and fully removed


def test_fapu_from_the_neutral_frame(rng: np.random.Generator) -> None:
    faces = synthetic_face(rng, 10)
    result = landmarks_to_faps(LandmarkTrack(faces, np.arange(10) / FPS, FPS, 360, 288))
    assert result.neutral == 0
    assert result.fapu.mw0 == pytest.approx(50.0)  # corners at x = -25 / +25
    assert result.fapu.mns0 == pytest.approx(30.0)  # corners' line y = 50, nose base y = 20
    assert np.all(result.faps[0] == 0.0)


def test_neutral_choice(rng: np.random.Generator) -> None:
    faces = synthetic_face(rng, 40)
    gap = faces[:, LANDMARK_POINTS["2.3"], 1] - faces[:, LANDMARK_POINTS["2.2"], 1]
    faces[0, LANDMARK_POINTS["2.3"], 1] += 5.0  # the first frame is not closed
    assert choose_neutral(faces, "first") == 0
    closed = choose_neutral(faces, "most-closed")
    assert gap[closed] == pytest.approx(gap[1:].min())
    assert choose_neutral(faces, 7) == 7
    with pytest.raises(InputError, match="neutral must be"):
        choose_neutral(faces, "middle")
    faces[:3] = np.nan
    assert choose_neutral(faces, "first") == 3
    with pytest.raises(InputError, match="neutral frame 1 has no face"):
        choose_neutral(faces, 1)


def test_short_gaps_are_interpolated_long_ones_reported(rng: np.random.Generator) -> None:
    faces = synthetic_face(rng, 100)
    faces[10:14] = np.nan  # 0.16 s: filled
    faces[40:60] = np.nan  # 0.8 s: reported
    faces[95:] = np.nan  # at the end: cannot be interpolated
    filled, long_gaps = fill_short_gaps(faces, FPS, 0.2)
    assert long_gaps == [(40, 60), (95, 100)]
    assert np.all(np.isfinite(filled[10:14])) and np.isnan(filled[40:60]).all()
    result = landmarks_to_faps(LandmarkTrack(faces, np.arange(100) / FPS, FPS, 360, 288))
    assert result.frames_lost == 4 + 20 + 5 and result.long_gaps == [(40, 60), (95, 100)]
    assert np.isnan(result.faps[40:60]).all() and np.all(np.isfinite(result.faps[10:14]))


def test_no_face_at_all_is_a_clear_error() -> None:
    empty = np.full((5, N_LANDMARKS, 3), np.nan)
    with pytest.raises(InputError, match="no face found in any of the 5 frames"):
        landmarks_to_faps(LandmarkTrack(empty, np.arange(5) / FPS, FPS, 100, 100))


CAPTURE_OK, CAPTURE_WHY = capture_available()
needs_capture = pytest.mark.skipif(not CAPTURE_OK, reason=CAPTURE_WHY)


@needs_capture
def test_mediapipe_on_a_real_grid_clip_lip_opening_follows_the_audio(shared_data: Path) -> None:
    from mouthpiece.video.reader import read_audio

    clip = shared_data / "av" / "grid" / "lwbsza.mpg"
    track = run_worker(clip)
    assert track.landmarks.shape == (75, N_LANDMARKS, 3) and track.fps == 25.0
    result = landmarks_to_faps(track)
    assert result.frames_lost == 0 and np.all(np.isfinite(result.faps))
    y, sr, _ = read_audio(clip)
    hop = sr / result.fps
    energy = np.array([np.log(np.mean(y[int(k * hop): int((k + 1) * hop)] ** 2) + 1e-6) for k in range(result.frames)])
    opening = -(result.faps[:, 0] + result.faps[:, 1])  # 51 down + 52 up both close the mouth
    r = np.corrcoef(opening, energy)[0, 1]
    assert r > 0.4, f"lip opening vs audio log-energy r = {r:.2f}"
    # the silent lead-in (first 0.5 s) is still compared with the speech
    assert np.ptp(opening[:12]) < 0.5 * np.ptp(opening)


@needs_capture
def test_worker_reports_unreadable_video(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"\x00garbage" * 200)
    with pytest.raises(InputError, match="cannot read video file"):
        run_worker(bad)
