"""Qualisys TSV reader: the real marker-glove export (its bundled excerpt and the whole file), header
quirks, gaps, bad input and the config overrides."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from dsmc_testutil import ROOT, dsmc, shared_file

from pipeline import landmarks
from pipeline.config import IngestConfig, LandmarksConfig
from pipeline.errors import CaptureFormatError
from pipeline.formats import read_capture

GLOVE = ROOT / "data" / "fixtures" / "dfki_glove_pillow_qualisys_100.tsv"
GLOVE_MAPPING = {"right_shoulder": "right_shoulder", "right_elbow": "right_elbow",
                 "right_wrist": "hand_left+hand_right", "right_hand": "hand_top"}
"""The README's landmark mapping for the glove's marker names."""


def _lines() -> list[str]:
    return GLOVE.read_text().splitlines()


def _write(tmp_path: Path, lines: list[str], name: str = "t.tsv") -> Path:
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def test_the_bundled_glove_excerpt():
    cap = read_capture(GLOVE, IngestConfig())
    assert cap.source.format == "tsv"
    assert cap.points.shape == (100, 21, 3) and cap.rate_hz == 100.0
    assert cap.point_names[:3] == ("hand_top", "hand_left", "hand_right") and cap.point_names[-1] == "pillow_right"
    np.testing.assert_allclose(cap.time, np.arange(100) / 100.0)
    assert cap.source.units == "mm" and cap.source.up_axis == "z"
    # The excerpt keeps the source's header: 6000 frames declared, 100 held; the rows win.
    assert cap.source.frames_in_file == 6000 and any("NO_OF_FRAMES says 6000" in w for w in cap.warnings)
    # Frame 1's hand_top is (110.406, 135.075, 460.584) mm in the file: metres, Z up, as written.
    np.testing.assert_allclose(cap.points[0, 0], [0.110406, 0.135075, 0.460584], atol=1e-9)
    assert cap.source.extra["trajectory_types"][10] == "Mixed"


def test_the_whole_glove_recording_equals_its_trc_copy():
    """The shared TSV and the TRC converted from it hold the same values: the same points and gaps."""
    tsv = read_capture(shared_file("tsv/dfki_glove_pillow_qualisys.tsv"), IngestConfig())
    trc = read_capture(shared_file("trc/dfki_glove_pillow.trc"), IngestConfig(up_axis="z"))
    assert tsv.points.shape == (6000, 21, 3) and not tsv.warnings
    gaps = np.isnan(tsv.points[..., 0])
    assert gaps.sum() == 613 and np.array_equal(gaps, np.isnan(trc.points[..., 0]))
    np.testing.assert_allclose(tsv.points[~gaps], trc.points[~gaps], rtol=0, atol=1e-12)
    np.testing.assert_allclose(tsv.time, trc.time)


def test_the_readme_mapping_gives_a_right_arm():
    cap = read_capture(GLOVE, IngestConfig())
    lm = landmarks.resolve(cap, "auto", GLOVE_MAPPING, require=True)
    assert lm.sides == ("right",)
    table = landmarks.table(cap, lm, LandmarksConfig())
    wrist, ok = table.path("right_wrist")
    assert ok.all()
    names = list(cap.point_names)
    want = (cap.points[:, names.index("hand_left")] + cap.points[:, names.index("hand_right")]) / 2
    np.testing.assert_allclose(wrist, want, atol=1e-12)


def test_zeros_and_empty_cells_are_gaps(tmp_path):
    lines = _lines()
    cells = lines[13].split("\t")
    cells[2:5] = ["0.000", "0.000", "0.000"]  # hand_top unmeasured, as QTM writes it
    cells[5:8] = ["", "", ""]  # hand_left left empty
    cells[8] = "0.000"  # one coordinate at 0 is a real value
    lines[13] = "\t".join(cells)
    cap = read_capture(_write(tmp_path, lines), IngestConfig())
    assert np.isnan(cap.points[1, 0]).all() and np.isnan(cap.points[1, 1]).all()
    assert np.isfinite(cap.points[1, 2]).all() and cap.points[1, 2, 0] == 0.0
    assert cap.source.extra["gaps_at_origin"] == 1


def test_huge_declared_counts_do_not_allocate(tmp_path):
    lines = _lines()
    lines[0] = "NO_OF_FRAMES\t9223372036854775808"
    lines[2] = "NO_OF_MARKERS\t999999999"
    p = _write(tmp_path, lines)
    tracemalloc.start()
    cap = read_capture(p, IngestConfig())
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert cap.points.shape == (100, 21, 3) and peak < 50 * p.stat().st_size + (16 << 20)
    assert any("NO_OF_MARKERS says 999999999" in w for w in cap.warnings)


def test_rate_from_the_time_column_and_overrides(tmp_path):
    lines = [ln for ln in _lines() if not ln.startswith("FREQUENCY")]
    cap = read_capture(_write(tmp_path, lines), IngestConfig())
    assert cap.rate_hz == pytest.approx(100.0) and any("Time column" in w for w in cap.warnings)
    over = read_capture(GLOVE, IngestConfig(rate_hz=50.0, units="cm", up_axis="y"))
    assert over.rate_hz == 50.0 and over.source.up_axis == "y"
    np.testing.assert_allclose(over.time[:3], [0.0, 0.02, 0.04])
    # cm: every distance ten times the mm reading.
    mm = read_capture(GLOVE, IngestConfig())
    assert np.nanmax(np.linalg.norm(over.points, axis=2)) == pytest.approx(10 * np.nanmax(np.linalg.norm(mm.points, axis=2)))


def test_an_export_without_frame_and_time_columns(tmp_path):
    """Older QTM exports: the data follow the header directly, x y z per marker."""
    lines = _lines()
    head = [ln for ln in lines[:11]]
    data = ["\t".join(ln.split("\t")[2:]) for ln in lines[12:]]
    cap = read_capture(_write(tmp_path, head + data), IngestConfig())
    ref = read_capture(GLOVE, IngestConfig())
    assert cap.points.shape == ref.points.shape
    np.testing.assert_array_equal(cap.points, ref.points)
    assert cap.source.extra["time_from"].startswith("frame index")


@pytest.mark.parametrize("change, message", [
    (lambda ls: ["HELLO"] + ls[1:], "not a Qualisys TSV export"),
    (lambda ls: ls[:8] + ["DATA_INCLUDED\t6D"] + ls[9:], "only 3D marker exports"),
    (lambda ls: ls[:12], "no data rows"),
    (lambda ls: ls[:13] + ["2\t0.01\tabc"] + ls[14:], "line 14, column 3: 'abc' is not a number"),
    (lambda ls: ls[:11], "no data table"),
])
def test_bad_files_are_one_line_errors(tmp_path, change, message):
    with pytest.raises(CaptureFormatError, match=message) as info:
        read_capture(_write(tmp_path, change(_lines())), IngestConfig())
    assert "\n" not in str(info.value) and "t.tsv" in str(info.value)


def test_a_truncated_last_line_is_dropped(tmp_path):
    text = GLOVE.read_text()
    p = tmp_path / "cut.tsv"
    p.write_text(text[: len(text) - 200])
    cap = read_capture(p, IngestConfig())
    assert cap.points.shape[0] == 99 and any("incomplete" in w for w in cap.warnings)


def test_dsmc_inspect_describes_a_tsv():
    proc = dsmc("inspect", str(GLOVE), "--set", "landmarks.mapping={right_shoulder: right_shoulder, "
                "right_elbow: right_elbow, right_wrist: hand_left+hand_right, right_hand: hand_top}")
    assert proc.returncode == 0, proc.stderr
    assert "tsv" in proc.stdout and "21" in proc.stdout and "right" in proc.stdout
