"""Markerless tracking: frontalisation into the canonical face, speaker-level neutral and FAPU,
neutral choice, gap filling; MediaPipe on a real clip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mouthpiece.errors import InputError
from mouthpiece.video.canonical import canonical_available, canonical_face
from mouthpiece.video.mediapipe_tracker import (
    LANDMARK_POINTS,
    MARKERLESS_FAPS,
    N_LANDMARKS,
    NOSTRILS,
    LandmarkTrack,
    capture_available,
    choose_neutral,
    faps_against,
    fill_short_gaps,
    frontalise,
    landmarks_to_faps,
    neutral_of,
    run_worker,
    similarity_transform,
    speaker_neutral,
)

FPS = 25.0
CANONICAL_OK, CANONICAL_WHY = canonical_available()
needs_canonical = pytest.mark.skipif(not CANONICAL_OK, reason=CANONICAL_WHY)


def rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return rz @ rx @ ry


def lip_motion(n_frames: int, phase: float = 0.0) -> np.ndarray:
    """(n, 468, 3) displacement (cm, canonical axes) of lips and jaw: the mouth opens and closes."""
    t = np.arange(n_frames) / FPS
    opening = 0.6 * np.clip(np.sin(2 * np.pi * 1.3 * t + phase), 0, None)
    d = np.zeros((n_frames, N_LANDMARKS, 3))
    for name, gain in (("8.1", -0.3), ("2.2", -0.25), ("8.2", 1.0), ("2.3", 0.9), ("2.1", 1.2)):
        d[:, LANDMARK_POINTS[name], 1] += gain * opening
    d[:, LANDMARK_POINTS["8.3"], 0] += 0.2 * opening
    d[:, LANDMARK_POINTS["8.4"], 0] -= 0.2 * opening
    d[:, LANDMARK_POINTS["8.3"], 1] += 0.3 * opening
    d[:, LANDMARK_POINTS["8.4"], 1] += 0.25 * opening
    return d


def synthetic_face(n_frames: int, phase: float = 0.0) -> np.ndarray:
    """The canonical face (cm, image axes) with moving lips, frontal: the truth in the canonical frame."""
    return canonical_face()[None] + lip_motion(n_frames, phase)


def pose_per_frame(faces: np.ndarray, rng: np.random.Generator, *, width: float = 360, height: float = 288) -> np.ndarray:
    """What a camera gives: per frame a random 3-D rotation (yaw/pitch/roll up to ~30 deg), scale
    (face 5-15 px per cm) and translation, in pixels."""
    out = np.empty_like(faces)
    for k, face in enumerate(faces):
        yaw, pitch, roll = rng.uniform(-0.5, 0.5, 3)
        s, t = rng.uniform(5, 15), rng.uniform([0.3 * width, 0.3 * height, -50], [0.7 * width, 0.7 * height, 50])
        out[k] = s * face @ rotation(yaw, pitch, roll).T + t
    return out


def test_similarity_transform_recovers_a_known_pose(rng: np.random.Generator) -> None:
    x = rng.normal(size=(30, 3))
    r = rotation(0.3, -0.2, 0.5)
    y = 1.7 * x @ r.T + np.array([3.0, -1.0, 2.0])
    s, r_hat, t = similarity_transform(x, y)
    assert s == pytest.approx(1.7) and np.allclose(r_hat, r) and np.allclose(t, [3.0, -1.0, 2.0])


@needs_canonical
def test_canonical_face_is_mediapipes_model_in_image_axes() -> None:
    face = canonical_face()
    assert face.shape == (N_LANDMARKS, 3)
    # image axes: subject's right eye (33) on the image left, eyes above the mouth (y down),
    # nose tip (1) nearest the camera (smallest z)
    assert face[33, 0] < 0 < face[263, 0] and face[33, 1] < face[0, 1] < face[17, 1]
    assert np.argmin(face[:, 2]) in (1, 4) and face[NOSTRILS[0], 0] < 0 < face[NOSTRILS[1], 0]


@needs_canonical
def test_frontalisation_makes_faps_independent_of_head_pose(rng: np.random.Generator) -> None:
    truth = synthetic_face(60)
    seen = pose_per_frame(truth, rng)
    aligned, residual = frontalise(seen)
    assert residual.max() < 1e-9
    np.testing.assert_allclose(aligned, truth, atol=1e-9)  # back in the canonical frame, cm
    frontal = landmarks_to_faps(LandmarkTrack(truth, np.arange(60) / FPS, FPS, 360, 288))
    posed = landmarks_to_faps(LandmarkTrack(seen, np.arange(60) / FPS, FPS, 360, 288))
    assert posed.fap_ids == MARKERLESS_FAPS and np.ptp(frontal.faps[:, 1]) > 100  # the lips really move
    np.testing.assert_allclose(posed.faps, frontal.faps, atol=1e-6)
    assert posed.fapu.mns0 == pytest.approx(frontal.fapu.mns0) and posed.fapu.mw0 == pytest.approx(frontal.fapu.mw0)
    # without frontalisation the head motion swamps the lips
    raw = {name: seen[:, i, :2] for name, i in LANDMARK_POINTS.items()}
    from mouthpiece.faps import fap_values

    assert np.abs(fap_values(raw, frontal.fapu, list(MARKERLESS_FAPS)) - frontal.faps).max() > 300


@needs_canonical
def test_two_clips_in_different_poses_share_one_frame(rng: np.random.Generator) -> None:
    """The old per-clip alignment measured each clip in its neutral frame's pose; the canonical
    frame is the same for every clip, so a speaker's clips get the same FAPs for the same lips."""
    truth = synthetic_face(40)
    a = frontalise(pose_per_frame(truth, rng))[0]
    b = frontalise(pose_per_frame(truth, rng))[0]
    np.testing.assert_allclose(a, b, atol=1e-9)


@needs_canonical
def test_speaker_neutral_is_shared_across_clips(rng: np.random.Generator) -> None:
    clip1 = synthetic_face(50, phase=0.3)  # never fully closed: its sine starts open
    clip2 = synthetic_face(80, phase=-2.0)  # closed for a while
    clip1[:, LANDMARK_POINTS["2.3"], 1] += 0.05  # clip 1's lips never close as far
    clips = [frontalise(pose_per_frame(c, rng))[0] for c in (clip1, clip2)]
    c, k = speaker_neutral(clips, "most-closed")
    assert c == 1  # the most-closed frame is in clip 2 ...
    points, fapu = neutral_of(clips[c][k])
    f1, f2 = (faps_against(x, points, fapu) for x in clips)
    assert np.all(f2[k] == 0.0)
    # ... and both clips are measured against it: where clip 1's lips equal clip 2's closed lips
    # plus the 0.05 cm offset, FAP 52 says exactly that offset, not 0
    col = list(MARKERLESS_FAPS).index(52)
    closed1 = int(np.argmin(np.abs(lip_motion(50, 0.3)[:, LANDMARK_POINTS["8.2"], 1])))
    assert f1[closed1, col] == pytest.approx(-lip_motion(50, 0.3)[closed1, LANDMARK_POINTS["8.2"], 1] / fapu.mns, abs=1e-6)
    # FAPU from the canonical neutral: MW0 = corner distance, MNS0 = nostrils' line to corners' line
    face = clips[c][k]
    assert fapu.mw0 == pytest.approx(np.linalg.norm(face[291, :2] - face[61, :2]))
    assert fapu.mns0 == pytest.approx(abs((face[291, 1] + face[61, 1]) / 2 - face[list(NOSTRILS), 1].mean()))
    assert speaker_neutral(clips, "first") == (0, 0)


def test_landmark_table_is_mpeg4s_lip_feature_points() -> None:
    # MPEG-4 (ISO/IEC 14496-2 Annex C) feature points of the lips: 8.1 / 8.2 the outer lip's upper
    # / lower midpoints, 2.2 / 2.3 the inner lip's; 8.3 the LEFT and 8.4 the RIGHT outer corner,
    # left and right being the subject's own (8.3 is moved by FAP 53 stretch_l_cornerlip_o).
    # MediaPipe's face mesh names sides from the subject too (263 is in FACEMESH_LEFT_EYE):
    # 291 is the subject's left mouth corner, 61 the right one -- on an unmirrored picture the
    # subject's left corner is on the image's right.
    assert LANDMARK_POINTS["8.1"] == 0 and LANDMARK_POINTS["8.2"] == 17
    assert LANDMARK_POINTS["8.3"] == 291 and LANDMARK_POINTS["8.4"] == 61
    assert LANDMARK_POINTS["2.2"] == 13 and LANDMARK_POINTS["2.3"] == 14


@needs_canonical
def test_landmark_table_on_the_canonical_face_moves_the_named_faps() -> None:
    face = canonical_face()  # cm, image axes: x to the image's right, y down
    at = {name: face[i] for name, i in LANDMARK_POINTS.items()}
    assert at["8.1"][1] < at["2.2"][1] < at["2.3"][1] < at["8.2"][1]  # top to bottom
    assert at["8.4"][0] < 0 < at["8.3"][0] and np.sign(at["8.3"][0]) == np.sign(face[263, 0])  # 8.3: subject's left
    points, fapu = neutral_of(face)
    moved = np.repeat(face[None], 4, axis=0)
    moved[1, 291, 0] += 0.3  # the subject's left corner outward: FAP 53 stretch_l_cornerlip_o > 0 alone
    moved[2, 61, 0] -= 0.3  # the subject's right corner outward: FAP 54 stretch_r_cornerlip_o > 0 alone
    moved[3, 0, 1] += 0.3  # the upper outer lip midpoint down: FAP 51 lower_t_midlip_o > 0 alone
    faps = faps_against(moved, points, fapu, (51, 52, 53, 54))
    assert np.all(faps[0] == 0.0)
    for frame, column, unit in ((1, 2, fapu.mw), (2, 3, fapu.mw), (3, 0, fapu.mns)):
        assert faps[frame, column] == pytest.approx(0.3 / unit), faps[frame]
        assert np.all(np.delete(faps[frame], column) == 0.0), faps[frame]


def test_neutral_is_the_first_frame_with_a_face_by_default(rng: np.random.Generator) -> None:
    faces = rng.normal(size=(20, N_LANDMARKS, 3))
    faces[:2] = np.nan  # no face in the first two frames
    assert choose_neutral(faces) == 2
    assert speaker_neutral([faces, rng.normal(size=(5, N_LANDMARKS, 3))]) == (0, 2)


def test_neutral_choice(rng: np.random.Generator) -> None:
    faces = rng.normal(size=(40, N_LANDMARKS, 3))
    faces[:, LANDMARK_POINTS["8.3"], 0], faces[:, LANDMARK_POINTS["8.4"], 0] = 3.0, -3.0
    faces[:, LANDMARK_POINTS["8.3"], 1] = faces[:, LANDMARK_POINTS["8.4"], 1] = 0.0
    faces[:, LANDMARK_POINTS["2.2"]] = 0.0
    faces[:, LANDMARK_POINTS["2.3"]] = 0.0
    faces[:, LANDMARK_POINTS["2.3"], 1] = gap = rng.uniform(0.1, 1.0, 40)
    assert choose_neutral(faces, "first") == 0
    assert choose_neutral(faces, "most-closed") == int(np.argmin(gap))
    assert choose_neutral(faces, 7) == 7
    with pytest.raises(InputError, match="neutral must be"):
        choose_neutral(faces, "middle")
    faces[:3] = np.nan
    assert choose_neutral(faces, "first") == 3
    with pytest.raises(InputError, match="neutral frame 1 has no face"):
        choose_neutral(faces, 1)


@needs_canonical
def test_short_gaps_are_interpolated_long_ones_reported(rng: np.random.Generator) -> None:
    faces = pose_per_frame(synthetic_face(100), rng)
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
