"""MPEG-4 Facial Animation Parameters: the table, FAPU, feature points -> FAP values, rates, files.

Coordinates are image-like by default: x to the right of the picture, y *down*.  The subject
faces the camera, so the subject's left mouth corner (feature point 8.3) has the larger x.

FAP values are displacements from the neutral face in FAP units (FAPU): a vertical lip FAP
of 1 means ``MNS = MNS0 / 1024``, a horizontal one ``MW = MW0 / 1024``, where MNS0 is the
distance from the nostrils' line to the mouth corners' line and MW0 the distance between
the mouth corners, both on the neutral face (paper section 3.2, Fig. 2).

Note on FAPs 59 and 60: the paper's Table 1 puts FAP 59 at feature point 8.4 and FAP 60 at
8.3, and its Table 2 computes them so.  ISO/IEC 14496-2 names FAP 59 ``raise_l_cornerlip_o``
(8.3) and FAP 60 ``raise_r_cornerlip_o`` (8.4).  We follow the paper, whose data and numbers
we reproduce; the two corners move almost symmetrically in speech, so the swap is harmless
for an MPEG-4 player.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .errors import InputError

Unit = Literal["MNS", "MW"]
Direction = Literal["down", "up", "left", "right"]


@dataclass(frozen=True)
class Fap:
    """One MPEG-4 FAP: which feature point it moves, in which unit and direction."""

    id: int
    name: str
    feature_point: str
    unit: Unit
    positive: Direction
    group: int
    description: str

    @property
    def axis(self) -> int:
        """0 for horizontal (x), 1 for vertical (y)."""
        return 0 if self.positive in ("left", "right") else 1


FAP_TABLE: dict[int, Fap] = {
    f.id: f
    for f in (
        Fap(3, "open_jaw", "2.1", "MNS", "down", 2, "Vertical jaw displacement (chin)"),
        Fap(4, "lower_t_midlip", "2.2", "MNS", "down", 2, "Vertical top middle inner lip displacement"),
        Fap(5, "raise_b_midlip", "2.3", "MNS", "up", 2, "Vertical bottom middle inner lip displacement"),
        Fap(51, "lower_t_midlip_o", "8.1", "MNS", "down", 8, "Vertical top middle outer lip displacement"),
        Fap(52, "raise_b_midlip_o", "8.2", "MNS", "up", 8, "Vertical bottom middle outer lip displacement"),
        Fap(53, "stretch_l_cornerlip_o", "8.3", "MW", "left", 8, "Horizontal displacement of left outer lip corner"),
        Fap(54, "stretch_r_cornerlip_o", "8.4", "MW", "right", 8, "Horizontal displacement of right outer lip corner"),
        Fap(55, "lower_t_lip_lm_o", "8.5", "MNS", "down", 8, "Vertical displacement of midpoint between left corner and middle of top outer lip"),
        Fap(56, "lower_t_lip_rm_o", "8.6", "MNS", "down", 8, "Vertical displacement of midpoint between right corner and middle of top outer lip"),
        Fap(57, "raise_b_lip_lm_o", "8.7", "MNS", "up", 8, "Vertical displacement of midpoint between left corner and middle of bottom outer lip"),
        Fap(58, "raise_b_lip_rm_o", "8.8", "MNS", "up", 8, "Vertical displacement of midpoint between right corner and middle of bottom outer lip"),
        # Paper Table 1: 59 at 8.4, 60 at 8.3 (see the module note).
        Fap(59, "raise_cornerlip_o_8.4", "8.4", "MNS", "up", 8, "Vertical displacement at 8.4 (paper Table 1)"),
        Fap(60, "raise_cornerlip_o_8.3", "8.3", "MNS", "up", 8, "Vertical displacement at 8.3 (paper Table 1)"),
    )
}

PAPER_FAPS: tuple[int, ...] = (51, 52, 59, 60)
"""The paper's visual vector (Table 1)."""

RICH_FAPS: tuple[int, ...] = (3, 4, 5, 51, 52, 53, 54, 55, 56, 57, 58, 59, 60)


def fap(fap_id: int) -> Fap:
    """The table entry of ``fap_id``; a clear error for FAPs the product does not use."""
    try:
        return FAP_TABLE[int(fap_id)]
    except KeyError:
        raise InputError(f"FAP {fap_id} is not supported; supported FAPs: {sorted(FAP_TABLE)}") from None


def feature_points_for(fap_ids: Iterable[int]) -> list[str]:
    """The feature points needed to compute ``fap_ids`` (sorted, unique)."""
    return sorted({fap(i).feature_point for i in fap_ids}, key=lambda p: tuple(int(s) for s in p.split(".")))


@dataclass(frozen=True)
class Fapu:
    """Facial animation parameter units measured on a neutral face, in the tracks' length unit."""

    mns0: float
    mw0: float

    def __post_init__(self) -> None:
        for name in ("mns0", "mw0"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise InputError(f"{name} must be a positive finite length, got {value}")

    @property
    def mns(self) -> float:
        return self.mns0 / 1024.0

    @property
    def mw(self) -> float:
        return self.mw0 / 1024.0

    def unit(self, unit: Unit) -> float:
        return self.mns if unit == "MNS" else self.mw

    @classmethod
    def from_neutral(cls, corner_left: Sequence[float], corner_right: Sequence[float], nose_y: float) -> Fapu:
        """FAPU from the neutral face: mouth corners 8.3 / 8.4 as (x, y) and the nostrils' line y.

        MW0 is the distance between the corners; MNS0 the vertical distance from the nostrils'
        line to the line through the corners (paper Fig. 2 b).
        """
        left = np.asarray(corner_left, dtype=float)
        right = np.asarray(corner_right, dtype=float)
        mw0 = float(np.hypot(*(left - right)))
        mns0 = float(abs((left[1] + right[1]) / 2.0 - nose_y))
        return cls(mns0=mns0, mw0=mw0)


def fap_values(
    tracks: Mapping[str, np.ndarray],
    fapu: Fapu,
    fap_ids: Sequence[int] = PAPER_FAPS,
    *,
    neutral: int | Mapping[str, np.ndarray] = 0,
    y_down: bool = True,
) -> np.ndarray:
    """FAP values from feature-point tracks, exactly as the paper's Table 2.

    Parameters
    ----------
    tracks : mapping of feature point name ("8.1", ...) -> np.ndarray [shape=(n_frames, 2)]
        (x, y) per frame, NaN where the point was lost.
    fapu : Fapu
    fap_ids : FAPs to compute, in output column order.
    neutral : int or mapping
        Index of the neutral frame (paper: the first), or the neutral positions themselves
        (mapping of point -> (x, y)).
    y_down : bool
        True for image coordinates (y grows downwards), False for y up.

    Returns
    -------
    np.ndarray [shape=(n_frames, len(fap_ids))], float64, in FAPU.  E.g. FAP 51 =
    ``(8.1_t.y - 8.1_neutral.y) / MNS`` and FAP 52 = ``(8.2_neutral.y - 8.2_t.y) / MNS``.
    """
    needed = feature_points_for(fap_ids)
    missing = [p for p in needed if p not in tracks]
    if missing:
        raise InputError(f"feature point tracks missing for {missing} (needed by FAPs {list(fap_ids)})")
    lengths = {p: np.asarray(tracks[p]).shape for p in needed}
    n = {shape[0] for shape in lengths.values()}
    if len(n) != 1 or any(len(s) != 2 or s[1] != 2 for s in lengths.values()):
        raise InputError(f"every track must be (n_frames, 2) with equal n_frames, got {lengths}")
    n_frames = n.pop()
    out = np.empty((n_frames, len(fap_ids)))
    for column, fap_id in enumerate(fap_ids):
        entry = fap(fap_id)
        track = np.asarray(tracks[entry.feature_point], dtype=float)
        if isinstance(neutral, Mapping):
            rest = np.asarray(neutral[entry.feature_point], dtype=float)
        else:
            if not 0 <= neutral < n_frames:
                raise InputError(f"neutral frame {neutral} outside 0..{n_frames - 1}")
            rest = track[neutral]
        displacement = track[:, entry.axis] - rest[entry.axis]
        # Sign: +1 when the positive direction is the coordinate's increasing direction.
        if entry.axis == 1:
            sign = 1.0 if (entry.positive == "down") == y_down else -1.0
        else:
            sign = 1.0 if entry.positive == "left" else -1.0  # subject's left = image +x
        out[:, column] = sign * displacement / fapu.unit(entry.unit) + 0.0  # no negative zeros
    return out


def frame_times(n_frames: int, rate: float, offset: float = 0.0) -> np.ndarray:
    """Times (s) of frames ``0..n_frames-1`` at ``rate`` frames per second."""
    return offset + np.arange(n_frames) / float(rate)


def resample_track(values: np.ndarray, src_rate: float, dst_rate: float, n_out: int | None = None) -> np.ndarray:
    """Resample a track ``(n_frames, n)`` from ``src_rate`` to ``dst_rate`` frames/s.

    Frame k of a track sits at time ``k / rate``.  Shape-preserving cubic (PCHIP) interpolation
    between frames (no overshoot), the end values held beyond them; NaN (lost frames) are interpolated over first.  When
    down-sampling, the track is first low-passed with a Gaussian of sigma = half the output
    period so that nothing aliases.  ``n_out`` defaults to the same duration: a frame stands for ``1 / rate``
    seconds, so ``n_in`` frames at ``src_rate`` become ``round(n_in * dst_rate / src_rate)``.
    """
    values = np.asarray(values, dtype=float)
    if values.ndim == 1:
        return resample_track(values[:, None], src_rate, dst_rate, n_out)[:, 0]
    if values.ndim != 2 or values.shape[0] == 0:
        raise InputError(f"track must be (n_frames, n) with n_frames > 0, got shape {values.shape}")
    if src_rate <= 0 or dst_rate <= 0:
        raise InputError(f"frame rates must be positive, got {src_rate} -> {dst_rate}")
    values = interpolate_gaps(values)
    if dst_rate < src_rate:
        from scipy.ndimage import gaussian_filter1d

        values = gaussian_filter1d(values, sigma=0.5 * src_rate / dst_rate, axis=0, mode="nearest")
    if n_out is None:
        n_out = max(1, int(round(values.shape[0] * dst_rate / src_rate)))
    src_t = frame_times(values.shape[0], src_rate)
    dst_t = np.clip(frame_times(n_out, dst_rate), src_t[0], src_t[-1])
    if values.shape[0] < 3:
        return np.stack([np.interp(dst_t, src_t, values[:, j]) for j in range(values.shape[1])], axis=1)
    from scipy.interpolate import PchipInterpolator

    return PchipInterpolator(src_t, values, axis=0)(dst_t)


def interpolate_gaps(values: np.ndarray) -> np.ndarray:
    """Fill NaN frames of each column by linear interpolation (ends held). All-NaN is an error."""
    values = np.array(values, dtype=float)
    t = np.arange(values.shape[0])
    for j in range(values.shape[1]):
        bad = ~np.isfinite(values[:, j])
        if bad.all():
            raise InputError(f"column {j} of the track has no finite value")
        if bad.any():
            values[bad, j] = np.interp(t[bad], t[~bad], values[~bad, j])
    return values


# -- files ---------------------------------------------------------------------------------------

def write_fap_csv(path: str | Path, values: np.ndarray, fap_ids: Sequence[int], rate: float) -> None:
    """Write ``time_s,fap51,...`` rows (values in FAPU)."""
    values = np.asarray(values, dtype=float)
    header = ",".join(["time_s"] + [f"fap{i}" for i in fap_ids])
    table = np.column_stack([frame_times(len(values), rate), values])
    np.savetxt(path, table, delimiter=",", header=header, comments="", fmt="%.6g")


def read_fap_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Read a ``.fap.csv`` -> (times (n,), values (n, k), fap ids).  Errors name the file and row."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as handle:
            header = handle.readline().strip().split(",")
    except OSError as exc:
        raise InputError(f"cannot read FAP file {path}: {exc}") from exc
    if not header or header[0] != "time_s" or len(header) < 2:
        raise InputError(f"{path}: header must start with 'time_s' and name at least one FAP, got {header}")
    try:
        fap_ids = [int(h.removeprefix("fap")) for h in header[1:] if h.startswith("fap")]
    except ValueError:
        raise InputError(f"{path}: bad FAP column names {header[1:]}") from None
    if len(fap_ids) != len(header) - 1:
        raise InputError(f"{path}: every column after time_s must be fapN, got {header[1:]}")
    for i in fap_ids:
        fap(i)
    try:
        table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from exc
    if table.shape[0] == 0:
        raise InputError(f"{path}: no frames")
    if table.shape[1] != len(header):
        raise InputError(f"{path}: rows have {table.shape[1]} columns, header has {len(header)}")
    if not np.all(np.isfinite(table)):
        raise InputError(f"{path}: {int(np.sum(~np.isfinite(table)))} values are NaN or infinite")
    return table[:, 0], table[:, 1:], fap_ids


def track_rate(times: np.ndarray) -> float:
    """Frame rate of a uniformly sampled track from its time stamps."""
    if len(times) < 2:
        raise InputError("need at least two frames to know a track's frame rate")
    step = np.diff(times)
    if np.any(step <= 0) or np.ptp(step) > 0.01 * np.median(step) + 1e-6:
        raise InputError("track time stamps must be increasing and uniformly spaced")
    return 1.0 / float(np.median(step))


N_MPEG4_FAPS = 68


def write_fap_file(path: str | Path, values: np.ndarray, fap_ids: Sequence[int], rate: float, name: str = "mouthpiece") -> None:
    """Write an MPEG-4 FAP file (the ASCII format of MPEG-4 face players such as Xface/FAE).

    Layout: a header ``2.1 NAME FPS N_FRAMES``; then per frame a mask line of 68 flags (one
    per FAP 1..68) and a line ``FRAME v1 v2 ...`` with the integer values of the masked FAPs
    in FAP order.
    """
    values = np.asarray(values, dtype=float)
    order = np.argsort(fap_ids)
    ids = [int(fap_ids[i]) for i in order]
    mask = ["0"] * N_MPEG4_FAPS
    for i in ids:
        mask[i - 1] = "1"
    mask_line = " ".join(mask)
    rate_text = f"{rate:g}"
    lines = [f"2.1 {name} {rate_text} {len(values)}"]
    for frame, row in enumerate(np.rint(values[:, order]).astype(int)):
        lines.append(mask_line)
        lines.append(" ".join([str(frame)] + [str(v) for v in row]))
    Path(path).write_text("\n".join(lines) + "\n", encoding="ascii")


def read_fap_file(path: str | Path) -> tuple[np.ndarray, list[int], float]:
    """Read an MPEG-4 FAP file -> (values (n_frames, k), fap ids, fps).  Only constant masks."""
    rows = [r for r in Path(path).read_text(encoding="ascii").splitlines() if r.strip() and not r.startswith("#")]
    head = rows[0].split()
    if len(head) < 4:
        raise InputError(f"{path}: FAP file header must be 'VERSION NAME FPS N_FRAMES', got {rows[0]!r}")
    rate, n_frames = float(head[2]), int(head[3])
    if len(rows) != 1 + 2 * n_frames:
        raise InputError(f"{path}: header says {n_frames} frames, file has {(len(rows) - 1) // 2}")
    ids: list[int] | None = None
    values = []
    for k in range(n_frames):
        mask = rows[1 + 2 * k].split()
        frame_ids = [i + 1 for i, m in enumerate(mask) if m == "1"]
        if ids is None:
            ids = frame_ids
        elif frame_ids != ids:
            raise InputError(f"{path}: frame {k} has a different FAP mask")
        data = rows[2 + 2 * k].split()
        if int(data[0]) != k or len(data) != 1 + len(frame_ids):
            raise InputError(f"{path}: malformed data line for frame {k}: {rows[2 + 2 * k]!r}")
        values.append([float(v) for v in data[1:]])
    return np.asarray(values), ids or [], rate
