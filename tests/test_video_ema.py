"""EMA readers on the real Haskins and MOCHA files: lip coils as marker ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mouthpiece.errors import InputError
from mouthpiece.video.ema import EMA_FAPU, HASKINS_FAPS, MOCHA_FAPS, ema_faps, read_haskins, read_mocha


@pytest.mark.parametrize("speaker", ["F01", "M01"])
def test_haskins_lip_coils(shared_data: Path, speaker: str) -> None:
    rec = read_haskins(shared_data / "ema" / "haskins" / f"{speaker}_B01_S01_R01_N.mat")
    assert rec.speaker == speaker and rec.rate == 100.0 and rec.sr == 44100
    assert set(rec.tracks) == {"8.1", "8.2", "8.3"} and rec.fap_ids == HASKINS_FAPS
    assert abs(rec.n_frames / rec.rate - len(rec.audio) / rec.sr) < 0.1
    ul, ll, corner = (rec.tracks[p] for p in ("8.1", "8.2", "8.3"))
    # z is up: the upper lip sits above the lower lip; the corner is lateral (~2-4 cm from the midline)
    assert np.median(ul[:, 1] - ll[:, 1]) > 10.0
    assert 15.0 < np.median(corner[:, 0] - ul[:, 0]) < 40.0
    faps = ema_faps(rec)
    assert faps.shape == (rec.n_frames, 4) and np.all(np.isfinite(faps))
    assert np.all(faps[0] == 0.0)
    # "The birch canoe slid on the smooth planks": the lower lip opens by several mm (tens of MNS),
    # downward = negative FAP 52; and the lips close again for b / m / p.
    opening = (ul[:, 1] - ll[:, 1]) - (ul[0, 1] - ll[0, 1])
    assert np.ptp(opening) > 5.0 and np.ptp(faps[:, 1]) > 100
    mns = EMA_FAPU.mns
    assert np.allclose(faps[:, 0] - (-faps[:, 1]), -opening / mns, atol=1e-6)


def test_ema_faps_neutral_is_the_first_frame_unless_chosen(shared_data: Path) -> None:
    rec = read_haskins(shared_data / "ema" / "haskins" / "F01_B01_S01_R01_N.mat")
    first, chosen = ema_faps(rec), ema_faps(rec, neutral=120)
    assert np.all(first[0] == 0.0) and np.all(chosen[120] == 0.0) and not np.all(chosen[0] == 0.0)
    # the same motion against another rest position: the tracks differ by the neutral's offset
    np.testing.assert_allclose(first - chosen, np.broadcast_to(first[120], first.shape), atol=1e-9)


def test_mocha_lip_coils(shared_data: Path) -> None:
    rec = read_mocha(shared_data / "ema" / "mocha" / "fsew0_001.ema")
    assert rec.speaker == "fsew0" and rec.sr == 16000 and rec.rate == pytest.approx(500.0)
    assert rec.fap_ids == MOCHA_FAPS
    ul, ll = rec.tracks["8.1"][:, 1], rec.tracks["8.2"][:, 1]
    assert np.median(ul - ll) > 0  # y up after the orientation check
    faps = ema_faps(rec)
    assert faps.shape == (rec.n_frames, 2) and np.all(np.isfinite(faps))
    # "This was easy for us": the labiodental /f/ (1.11-1.18 s) is the lips' closest approach
    gap = ul - ll
    t = np.arange(rec.n_frames) / rec.rate
    assert 1.05 < t[np.argmin(gap)] < 1.3


def test_ema_readers_refuse_bad_files(tmp_path: Path) -> None:
    bad = tmp_path / "x.mat"
    bad.write_bytes(b"not a mat file at all")
    with pytest.raises(InputError, match="cannot read Haskins"):
        read_haskins(bad)
    ema = tmp_path / "y.ema"
    ema.write_text("0 1 2 3\n0.002 1 2 3\n")
    with pytest.raises(InputError, match="expected 22 columns"):
        read_mocha(ema)
    with pytest.raises(InputError, match="not found"):
        read_mocha(tmp_path / "missing.ema")
