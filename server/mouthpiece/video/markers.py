"""The paper's marker tracker (section 3.2): four bright markers on the outer lip, filmed dark.

Per frame: binarise (Otsu, or a fixed level) -> closed contours (OpenCV) -> drop contours whose
area is under a threshold (noise) -> fit a circle/ellipse to each contour -> its centre is a
candidate feature point.  The candidate with the smallest y is 8.1, the largest y 8.2, the
smallest x 8.4 and the largest x 8.3 (image coordinates, y down; the subject faces the camera,
so their right corner 8.4 is on the image's left).  A frame with fewer than four candidates is
lost: its points are NaN.

The ellipse centre from a binary contour is quantised by the pixel grid; ``refine=True`` (the
default) replaces it by the background-subtracted intensity centroid over the blob (a few
pixels around the contour), which is unbiased for a symmetric spot and keeps sub-pixel
accuracy under blur and noise.  ``refine=False`` gives the paper's plain ellipse centre.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

MARKER_POINTS: tuple[str, ...] = ("8.1", "8.2", "8.3", "8.4")


@dataclass(frozen=True)
class MarkerConfig:
    """Settings of the marker detector.

    threshold : grey level (0-255) that separates markers from the background; None = Otsu.
    min_area : contours enclosing less than this many pixels are noise (paper: "area threshold").
    max_area : contours enclosing more are not markers (e.g. a lit face); None = no limit.
    blur_sigma : Gaussian pre-blur (pixels) against sensor noise before binarising; 0 = none.
    min_contrast : the binarisation level is at least the frame's median grey + this, so a frame
        with no marker (only noise, which Otsu would happily split) yields no candidate.
    refine : intensity-centroid refinement of each centre (see the module note).
    """

    threshold: float | None = None
    min_area: float = 12.0
    max_area: float | None = None
    blur_sigma: float = 1.0
    min_contrast: float = 40.0
    refine: bool = True

    def __post_init__(self) -> None:
        if self.threshold is not None and not 0 <= self.threshold <= 255:
            raise InputError(f"threshold must be a grey level in 0..255 or None, got {self.threshold}")
        if self.min_area < 0:
            raise InputError(f"min_area must be >= 0, got {self.min_area}")
        if self.max_area is not None and self.max_area <= self.min_area:
            raise InputError(f"max_area must exceed min_area ({self.min_area}), got {self.max_area}")
        if self.min_contrast < 0:
            raise InputError(f"min_contrast must be >= 0, got {self.min_contrast}")
        if self.blur_sigma < 0:
            raise InputError(f"blur_sigma must be >= 0, got {self.blur_sigma}")


def _as_gray(image: np.ndarray) -> np.ndarray:
    import cv2

    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    elif image.ndim != 2:
        raise InputError(f"frame must be (H, W) gray or (H, W, 3) BGR, got shape {image.shape}")
    if image.dtype != np.uint8:
        raise InputError(f"frame must be uint8, got dtype {image.dtype}")
    return image


def detect_markers(image: np.ndarray, config: MarkerConfig = MarkerConfig()) -> np.ndarray:
    """Centres ``(k, 2)`` (x, y in pixels, pixel centres at integers) of the bright markers in a frame."""
    import cv2

    gray = _as_gray(image)
    smooth = cv2.GaussianBlur(gray, (0, 0), config.blur_sigma) if config.blur_sigma > 0 else gray
    background = float(np.median(smooth))
    if config.threshold is None:
        level, _ = cv2.threshold(smooth, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        level = max(float(level), min(background + config.min_contrast, 254.0))
    else:
        level = float(config.threshold)
    _, binary = cv2.threshold(smooth, level, 255, cv2.THRESH_BINARY)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    centres = []
    labels = None
    if config.refine and contours:
        labels = np.zeros(gray.shape, np.int32)
        for index, contour in enumerate(contours):
            cv2.drawContours(labels, [contour], -1, index + 1, thickness=cv2.FILLED)
    for index, contour in enumerate(contours):
        area = cv2.contourArea(contour)
        if area < config.min_area or (config.max_area is not None and area > config.max_area):
            continue
        if len(contour) >= 5:
            (cx, cy), _axes, _angle = cv2.fitEllipse(contour)
        else:
            (cx, cy), _radius = cv2.minEnclosingCircle(contour)
        if labels is not None:
            cx, cy = _intensity_centroid(gray.astype(np.float64), contour, labels, index + 1, background)
        centres.append((cx, cy))
    return np.asarray(centres, dtype=float).reshape(-1, 2)


def _intensity_centroid(gray: np.ndarray, contour: np.ndarray, labels: np.ndarray, label: int,
                        background: float) -> tuple[float, float]:
    """Background-subtracted intensity centroid over the blob grown by 3 pixels.

    The grown mask stops 2 pixels short of every other bright blob, so nearby noise or a
    neighbouring marker does not pull the centre.
    """
    import cv2

    x, y, w, h = cv2.boundingRect(contour)
    pad = 3
    x0, y0 = max(x - pad - 2, 0), max(y - pad - 2, 0)
    x1, y1 = min(x + w + pad + 2, gray.shape[1]), min(y + h + pad + 2, gray.shape[0])
    window = labels[y0:y1, x0:x1]
    own = (window == label).astype(np.uint8)
    others = ((window != 0) & (window != label)).astype(np.uint8)
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * pad + 1, 2 * pad + 1))
    mask = (cv2.dilate(own, grow) > 0) & ~(cv2.dilate(others, np.ones((5, 5), np.uint8)) > 0)
    patch = gray[y0:y1, x0:x1] - background
    weights = np.where(mask, np.clip(patch, 0.0, None), 0.0)
    total = weights.sum()
    if total <= 0:
        moments = cv2.moments(contour)
        return moments["m10"] / moments["m00"], moments["m01"] / moments["m00"]
    yy, xx = np.mgrid[y0:y1, x0:x1]
    return float((weights * xx).sum() / total), float((weights * yy).sum() / total)


def assign_points(centres: np.ndarray) -> dict[str, np.ndarray] | None:
    """Extremal assignment (paper): min y -> 8.1, max y -> 8.2, min x -> 8.4, max x -> 8.3.

    Returns None when fewer than four candidates exist or when one candidate would be two
    points at once (an ambiguous frame).
    """
    centres = np.asarray(centres, dtype=float).reshape(-1, 2)
    if len(centres) < 4:
        return None
    picks = {
        "8.1": int(np.argmin(centres[:, 1])),
        "8.2": int(np.argmax(centres[:, 1])),
        "8.4": int(np.argmin(centres[:, 0])),
        "8.3": int(np.argmax(centres[:, 0])),
    }
    if len(set(picks.values())) < 4:
        return None
    return {point: centres[index].copy() for point, index in picks.items()}


def track_markers(frames: Iterable[np.ndarray], config: MarkerConfig = MarkerConfig()) -> dict[str, np.ndarray]:
    """Feature-point tracks ``{"8.1": (n_frames, 2), ...}`` from frames; lost frames are NaN."""
    rows: list[dict[str, np.ndarray] | None] = [assign_points(detect_markers(frame, config)) for frame in frames]
    if not rows:
        raise InputError("no frames to track")
    tracks = {p: np.full((len(rows), 2), np.nan) for p in MARKER_POINTS}
    for k, row in enumerate(rows):
        if row is not None:
            for point, xy in row.items():
                tracks[point][k] = xy
    return tracks


def marker_fapu(tracks: dict[str, np.ndarray], neutral: int, *, mns0: float | None = None):
    """FAPU for marker tracks at the neutral frame.

    MW0 is the distance between the corner markers 8.3 and 8.4.  The paper's four markers do
    not mark the nostrils, so MNS0 is taken as given (pixels) or, by default, estimated as
    0.6 x MW0 -- close to the mean adult ratio of the nose-base-to-mouth-corners height to
    the mouth width (~30 mm / 50 mm); FAP values scale with it.
    """
    from ..faps import Fapu

    left, right = tracks["8.3"][neutral], tracks["8.4"][neutral]
    if not (np.all(np.isfinite(left)) and np.all(np.isfinite(right))):
        raise InputError(f"neutral frame {neutral} has no markers; choose another neutral frame")
    mw0 = float(np.hypot(*(left - right)))
    return Fapu(mns0=float(mns0) if mns0 is not None else 0.6 * mw0, mw0=mw0)
