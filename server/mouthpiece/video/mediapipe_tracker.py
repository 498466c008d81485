"""Markerless lip tracking with MediaPipe face mesh, head motion removed, FAPs in FAPU.

MediaPipe (``mediapipe==0.10.21``, the last release that ships its face models in the wheel)
pins numpy<2 and protobuf<5, so it runs in its own environment ``.venv-capture`` (made by
``make -f mk/capture.mk capture-env``) as a subprocess: ``_mediapipe_worker.py`` writes the raw
landmarks to an ``.npz``; everything else happens here, in the main environment.

Post-processing, all pure functions:

1. ``frontalise``: per frame, the similarity transform (scale, 3-D rotation, translation;
   Umeyama/Kabsch) that best maps the *stable* landmarks -- forehead, nose bridge and tip, eye
   corners, cheekbones; never lips or jaw -- onto MediaPipe's canonical face model
   (``mouthpiece.video.canonical``; cm, image axes) is applied to all 468 landmarks.  Every clip
   lands in the same fixed frame, so yaw and pitch no longer project the lips differently per
   clip.  The worker's landmarks are isotropic pixels (x * width, y * height, z * width).
2. Feature points (x, y of the frontalised face, y down): 0 -> 8.1, 17 -> 8.2, 291 -> 8.3
   (subject's left corner), 61 -> 8.4, 13 -> 2.2, 14 -> 2.3, 152 -> 2.1; the nostrils' line
   through landmarks 98 / 327 (as the browser client).
3. Neutral face and FAPU: per clip (``choose_neutral``) or per speaker over all their clips
   (``speaker_neutral``, used by the corpus build); MW0 = |8.3 - 8.4|, MNS0 = nostrils' line to
   corners' line, both on that neutral (``neutral_of``).
4. FAPs exactly as the paper's Table 2 against that neutral (``faps_against``).

Frames without a face are NaN; gaps up to ``max_gap_s`` (0.2 s) are interpolated, longer ones
are kept NaN and reported.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, MouthpieceError
from ..faps import Fapu, fap_values
from .canonical import canonical_face

WORKER = Path(__file__).with_name("_mediapipe_worker.py")
N_LANDMARKS = 468

# Landmark indices (MediaPipe face mesh topology).  Left / right are the subject's own, in MPEG-4
# (ISO/IEC 14496-2 Annex C: 8.3 "left corner of outer lip contour", moved by FAP 53
# stretch_l_cornerlip_o) as in MediaPipe (263 belongs to FACEMESH_LEFT_EYE); in an unmirrored
# picture the subject's left is the image's right (larger x).
LANDMARK_POINTS: dict[str, int] = {
    "8.1": 0,  # upper outer lip midpoint
    "8.2": 17,  # lower outer lip midpoint
    "8.3": 291,  # subject's left mouth corner (image right)
    "8.4": 61,  # subject's right mouth corner (image left)
    "2.2": 13,  # upper inner lip midpoint
    "2.3": 14,  # lower inner lip midpoint
    "2.1": 152,  # chin
}
NOSE_BASE = 2
NOSTRILS = (98, 327)  # the nostrils' line for MNS0 (as the browser client)
STABLE_LANDMARKS: tuple[int, ...] = (
    10, 151, 9, 8, 168, 6, 197, 195, 5, 4,  # forehead midline, nose bridge, nose tip
    33, 133, 362, 263,  # eye corners
    234, 454, 127, 356, 93, 323,  # cheekbones / temples (face outline above the jaw)
)
MARKERLESS_FAPS: tuple[int, ...] = (51, 52, 59, 60, 53, 54, 3, 4, 5)

NeutralChoice = str | int  # "first", "most-closed", or a frame index


class CaptureEnvironmentMissing(MouthpieceError, RuntimeError):
    """The MediaPipe environment (.venv-capture) is not installed."""


def capture_python() -> Path:
    """The capture venv's python: ``$MOUTHPIECE_CAPTURE_PYTHON`` or ``<repo>/.venv-capture/bin/python``."""
    env = os.environ.get("MOUTHPIECE_CAPTURE_PYTHON")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / ".venv-capture" / "bin" / "python"


def capture_available() -> tuple[bool, str]:
    """Whether the worker can run here, and if not, why."""
    python = capture_python()
    if not python.is_file():
        return False, f"capture environment missing ({python}); run `make -f mk/capture.mk capture-env`"
    return True, ""


@dataclass
class LandmarkTrack:
    """Raw worker output: landmarks (n, 468, 3) in pixels (NaN = no face), frame times, size."""

    landmarks: np.ndarray
    times: np.ndarray
    fps: float
    width: int
    height: int


def run_worker(video: str | Path, *, timeout_s: float = 900.0) -> LandmarkTrack:
    """Run the MediaPipe worker on ``video`` in the capture environment."""
    ok, why = capture_available()
    if not ok:
        raise CaptureEnvironmentMissing(why)
    video = Path(video)
    if not video.is_file():
        raise InputError(f"video file not found: {video}")
    with tempfile.TemporaryDirectory(prefix="mouthpiece-mp-") as tmp:
        out = Path(tmp) / "landmarks.npz"
        env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
        env.setdefault("GLOG_minloglevel", "2")
        env.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
        try:
            proc = subprocess.run(
                [str(capture_python()), str(WORKER), str(video), str(out)],
                capture_output=True, text=True, timeout=timeout_s, env=env, stdin=subprocess.DEVNULL,
            )
        except subprocess.TimeoutExpired:
            raise InputError(f"{video}: face tracking took longer than {timeout_s:.0f} s") from None
        if proc.returncode != 0 or not out.is_file():
            message = _worker_message(proc.stderr) or f"worker exited with status {proc.returncode}"
            raise InputError(message if str(video) in message else f"{video}: {message}")
        with np.load(out) as data:
            return LandmarkTrack(
                landmarks=data["landmarks"].astype(np.float64),
                times=data["times"].astype(np.float64),
                fps=float(data["fps"]),
                width=int(data["width"]),
                height=int(data["height"]),
            )


def _worker_message(stderr: str) -> str:
    """The worker's own message, without MediaPipe/TFLite log noise."""
    noise = ("W0000", "I0000", "E0000", "INFO:", "WARNING: All log", "Created TensorFlow")
    lines = [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith(noise)]
    return lines[-1].strip() if lines else ""


# -- pure post-processing -------------------------------------------------------------------------

def similarity_transform(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares ``s, R, t`` with ``s * source @ R.T + t ~= target`` (Umeyama 1991), 2-D or 3-D."""
    source, target = np.asarray(source, float), np.asarray(target, float)
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    xs, xt = source - mu_s, target - mu_t
    cov = xt.T @ xs / len(source)
    u, d, vt = np.linalg.svd(cov)
    fix = np.ones(len(d))
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        fix[-1] = -1.0
    rotation = u @ np.diag(fix) @ vt
    var_s = (xs**2).sum() / len(source)
    scale = float((d * fix).sum() / var_s)
    translation = mu_t - scale * rotation @ mu_s
    return scale, rotation, translation


def frontalise(landmarks: np.ndarray, canonical: np.ndarray | None = None,
               stable: Sequence[int] = STABLE_LANDMARKS) -> tuple[np.ndarray, np.ndarray]:
    """Every frame mapped into ONE fixed frame: MediaPipe's canonical face (cm, x right, y down).

    Per frame, the similarity transform (scale, 3-D rotation, translation; Umeyama) that best maps
    the frame's *stable* landmarks onto the canonical face's is applied to all its landmarks, so
    head yaw, pitch, roll, distance and position are undone and clips of one speaker (and of
    different speakers) share a frame.  ``landmarks`` (n_frames, n_landmarks, 3) must have
    isotropic axes (pixels for x, y and z -- the worker scales MediaPipe's normalised x by the
    width, y by the height, z by the width).  Returns the aligned landmarks (NaN for lost
    frames) and the rms residual of the stable landmarks per frame (cm).
    """
    landmarks = np.asarray(landmarks, dtype=float)
    if landmarks.ndim != 3 or landmarks.shape[2] != 3:
        raise InputError(f"landmarks must be (n_frames, n_landmarks, 3), got {landmarks.shape}")
    if canonical is None:
        canonical = canonical_face()
    stable = list(stable)
    target = np.asarray(canonical, dtype=float)[stable]
    out = np.full_like(landmarks, np.nan)
    residual = np.full(len(landmarks), np.nan)
    for k in range(len(landmarks)):
        source = landmarks[k, stable]
        if not np.all(np.isfinite(source)):
            continue
        s, r, t = similarity_transform(source, target)
        out[k] = s * landmarks[k] @ r.T + t
        residual[k] = np.sqrt(np.mean(np.sum((out[k, stable] - target) ** 2, axis=1)))
    return out, residual


def lip_gap(landmarks: np.ndarray) -> np.ndarray:
    """Inner-lip opening per frame (|14 - 13|, in the landmarks' unit), NaN for lost frames."""
    return np.linalg.norm(landmarks[:, LANDMARK_POINTS["2.3"]] - landmarks[:, LANDMARK_POINTS["2.2"]], axis=1)


def choose_neutral(landmarks: np.ndarray, neutral: NeutralChoice = "first") -> int:
    """Index of the neutral frame: "first" (first frame with a face; the paper's choice),
    "most-closed" (smallest inner-lip gap relative to mouth width), or an explicit index."""
    found = np.all(np.isfinite(landmarks[:, STABLE_LANDMARKS, :]), axis=(1, 2)) & np.all(
        np.isfinite(landmarks[:, list(LANDMARK_POINTS.values()) + list(NOSTRILS), :]), axis=(1, 2))
    if not found.any():
        raise InputError("no frame has a face")
    if isinstance(neutral, (int, np.integer)) and not isinstance(neutral, bool):
        if not 0 <= neutral < len(landmarks):
            raise InputError(f"neutral frame {neutral} outside 0..{len(landmarks) - 1}")
        if not found[neutral]:
            raise InputError(f"neutral frame {neutral} has no face")
        return int(neutral)
    if neutral == "first":
        return int(np.argmax(found))
    if neutral == "most-closed":
        width = np.linalg.norm(landmarks[:, LANDMARK_POINTS["8.3"]] - landmarks[:, LANDMARK_POINTS["8.4"]], axis=1)
        ratio = np.where(found, lip_gap(landmarks) / width, np.inf)
        return int(np.argmin(ratio))
    raise InputError(f"neutral must be 'first', 'most-closed' or a frame index, got {neutral!r}")


def lost_runs(lost: np.ndarray) -> list[tuple[int, int]]:
    """Runs of True as ``(start, stop)`` half-open frame ranges."""
    lost = np.asarray(lost, dtype=bool)
    edges = np.diff(np.concatenate([[0], lost.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def fill_short_gaps(landmarks: np.ndarray, fps: float, max_gap_s: float = 0.2) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Linearly interpolate lost frames in runs of at most ``max_gap_s`` between found frames.

    Returns the filled landmarks and the long runs (start, stop) that stay NaN (runs touching the
    start or end of the clip cannot be interpolated and count as long).
    """
    landmarks = np.array(landmarks, dtype=float)
    lost = ~np.all(np.isfinite(landmarks), axis=(1, 2))
    max_frames = int(np.floor(max_gap_s * fps + 1e-9))
    long_runs = []
    for start, stop in lost_runs(lost):
        if start == 0 or stop == len(landmarks) or stop - start > max_frames:
            long_runs.append((start, stop))
            continue
        before, after = landmarks[start - 1], landmarks[stop]
        w = (np.arange(start, stop) - (start - 1))[:, None, None] / (stop - start + 1)
        landmarks[start:stop] = (1 - w) * before + w * after
    return landmarks, long_runs


def neutral_of(frame: np.ndarray) -> tuple[dict[str, np.ndarray], Fapu]:
    """Feature points (x, y) and FAPU of one frontalised neutral frame (468, 3).

    MW0 = |8.3 - 8.4|; MNS0 = the nostrils' line (mean y of landmarks 98 / 327) to the corners' line.
    """
    points = {name: frame[i, :2].copy() for name, i in LANDMARK_POINTS.items()}
    nose_y = float(np.mean(frame[list(NOSTRILS), 1]))
    return points, Fapu.from_neutral(points["8.3"], points["8.4"], nose_y)


def faps_against(aligned: np.ndarray, neutral_points: dict[str, np.ndarray], fapu: Fapu,
                 fap_ids: Sequence[int] = MARKERLESS_FAPS) -> np.ndarray:
    """FAPs (paper Table 2) of frontalised landmarks against a given neutral face."""
    points = {name: aligned[:, i, :2] for name, i in LANDMARK_POINTS.items()}
    return fap_values(points, fapu, list(fap_ids), neutral=neutral_points, y_down=True)


@dataclass
class FrontalTrack:
    """One clip's landmarks in the canonical frame, short gaps filled."""

    aligned: np.ndarray  # (n, 468, 3) cm, x right, y down; NaN in long gaps
    residual: np.ndarray  # (n,) rms stable-landmark fit residual, cm
    times: np.ndarray
    fps: float
    frames: int
    frames_lost: int  # frames with no face in the raw tracking (before gap filling)
    long_gaps: list[tuple[int, int]] = field(default_factory=list)


def frontalise_track(track: LandmarkTrack, *, max_gap_s: float = 0.2,
                     canonical: np.ndarray | None = None) -> FrontalTrack:
    """Raw worker landmarks -> gaps filled -> canonical frame (``frontalise``)."""
    raw = np.asarray(track.landmarks, dtype=float)
    if raw.ndim != 3 or raw.shape[1:] != (N_LANDMARKS, 3):
        raise InputError(f"landmarks must be (n_frames, {N_LANDMARKS}, 3), got {raw.shape}")
    frames_lost = int(np.sum(~np.all(np.isfinite(raw), axis=(1, 2))))
    if frames_lost == len(raw):
        raise InputError(f"no face found in any of the {len(raw)} frames")
    filled, long_gaps = fill_short_gaps(raw, track.fps, max_gap_s)
    aligned, residual = frontalise(filled, canonical)
    return FrontalTrack(aligned, residual, np.asarray(track.times, float), track.fps, len(raw), frames_lost, long_gaps)


def speaker_neutral(clips: Sequence[np.ndarray], neutral: NeutralChoice = "first") -> tuple[int, int]:
    """(clip, frame) of a speaker's neutral face over all their frontalised clips.

    "first" (the paper's choice, the default as everywhere): the first frame with a face of the
    first clip; "most-closed": the frame with the smallest inner-lip gap / mouth width over every
    clip; an index: that frame of the first clip.
    """
    if not clips:
        raise InputError("no clips to choose a neutral face from")
    if neutral == "most-closed":
        best = (np.inf, 0, 0)
        for c, aligned in enumerate(clips):
            try:
                k = choose_neutral(aligned, "most-closed")
            except InputError:
                continue
            width = np.linalg.norm(aligned[k, LANDMARK_POINTS["8.3"]] - aligned[k, LANDMARK_POINTS["8.4"]])
            ratio = float(lip_gap(aligned[k:k + 1])[0] / width)
            if ratio < best[0]:
                best = (ratio, c, k)
        if not np.isfinite(best[0]):
            raise InputError("no frame of any clip has a face")
        return best[1], best[2]
    return 0, choose_neutral(clips[0], neutral)


@dataclass
class LipTracking:
    """FAP tracks from a markerless tracking run."""

    faps: np.ndarray  # (n_frames, len(fap_ids)) FAPU, NaN in long gaps
    fap_ids: tuple[int, ...]
    fps: float
    fapu: Fapu  # in cm of the canonical face
    neutral: int
    frames: int
    frames_lost: int  # frames with no face in the raw tracking (before gap filling)
    long_gaps: list[tuple[int, int]] = field(default_factory=list)
    points: dict[str, np.ndarray] = field(default_factory=dict)  # frontalised (x, y) feature points


def landmarks_to_faps(
    track: LandmarkTrack,
    fap_ids: Sequence[int] = MARKERLESS_FAPS,
    *,
    neutral: NeutralChoice = "first",
    max_gap_s: float = 0.2,
    canonical: np.ndarray | None = None,
) -> LipTracking:
    """FAP tracks of one clip on its own: frontalised, neutral chosen within the clip."""
    front = frontalise_track(track, max_gap_s=max_gap_s, canonical=canonical)
    index = choose_neutral(front.aligned, neutral)
    neutral_points, fapu = neutral_of(front.aligned[index])
    faps = faps_against(front.aligned, neutral_points, fapu, fap_ids)
    points = {name: front.aligned[:, i, :2] for name, i in LANDMARK_POINTS.items()}
    return LipTracking(faps, tuple(fap_ids), track.fps, fapu, index, front.frames, front.frames_lost,
                       front.long_gaps, points)


def track_video(video: str | Path, fap_ids: Sequence[int] = MARKERLESS_FAPS, *, neutral: NeutralChoice = "first",
                max_gap_s: float = 0.2) -> LipTracking:
    """MediaPipe tracking of a video file -> FAP tracks (runs the worker in .venv-capture)."""
    return landmarks_to_faps(run_worker(video), fap_ids, neutral=neutral, max_gap_s=max_gap_s)


if __name__ == "__main__":  # pragma: no cover - manual check
    result = track_video(sys.argv[1])
    print(result.fapu, result.neutral, result.frames, result.frames_lost, result.long_gaps)
