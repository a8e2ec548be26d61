"""Adversarial captures through retarget and `dsmc run`: teleporting and frozen markers, captures of 0
or 1 frame, capture names that would leave --out, --out that is a file; mutated files fail alone (or
succeed with warnings) and the good file beside them gives the same results as alone."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from dsmc_testutil import SAMPLES, dsmc

from pipeline.config import IngestConfig, LandmarksConfig, RetargetConfig
from pipeline.errors import InputError
from pipeline.formats import read_capture
from pipeline.landmarks import resolve, table
from pipeline.retarget import retarget
from pipeline.run import _folder_names, safe_name

SHOULDERS = {"left": np.array([0.0, 0.175, 1.42]), "right": np.array([0.0, -0.175, 1.42])}
LENGTHS = {"left": 0.64, "right": 0.64}
TRC = SAMPLES / "pyomeca_markers.trc"  # 93 frames at 100 Hz; right hand = INDEX
RUN = ["--set", "learn.samples=1500", "--set", "video.enabled=false", "--set", "run.max_duration_s=2", "--no-progress"]


def _load(path: Path = TRC):
    cap = read_capture(path, IngestConfig())
    return cap, resolve(cap, "auto", {}, require=True)


def _with(cap, points=None, valid=None, n=None):
    """The capture with new points (and validity), or cut to its first ``n`` frames."""
    if n is not None:
        return dataclasses.replace(cap, points=cap.points[:n], valid=cap.valid[:n], time=cap.time[:n])
    pts = cap.points if points is None else points
    return dataclasses.replace(cap, points=pts, valid=np.isfinite(pts).all(axis=2) if valid is None else valid)


def _stage2(cap, lm, **landmarks_cfg):
    """The landmark table (spikes made gaps, frozen markers found) and the retargeted paths."""
    lt = table(cap, lm, LandmarksConfig(**landmarks_cfg))
    return lt, retarget(lt, RetargetConfig(), SHOULDERS, LENGTHS, where=cap.source.file)


def _arm_points(rt, side="right", frames=None):
    """The arm's retargeted points ``(N, 3)``, at the given capture frames (all of them by default)."""
    f = np.concatenate([s.frames for s in rt.arms[side].segments])
    p = np.concatenate([s.points for s in rt.arms[side].segments])
    return p if frames is None else p[np.searchsorted(f, frames)]


def _frames(rt, side="right"):
    return np.concatenate([s.frames for s in rt.arms[side].segments])


# -- retarget, directly ------------------------------------------------------------------------


@pytest.mark.parametrize("path", sorted(p for p in SAMPLES.iterdir() if p.suffix in (".bvh", ".c3d", ".trc", ".csv")),
                         ids=lambda p: p.name)
def test_real_captures_have_no_spike_or_frozen_marker(path):
    cap, lm = _load(path)
    lt, rt = _stage2(cap, lm)
    assert lt.spikes == {} and lt.frozen == {}
    assert not any("spike" in w or "still" in w for w in list(lt.warnings) + rt.warnings)


@pytest.mark.parametrize("frame", [0, 40, 92])
def test_a_teleporting_marker_becomes_a_gap(frame):
    cap, lm = _load()
    _, clean = _stage2(cap, lm)
    j = cap.index("INDEX")
    pts = np.array(cap.points)
    pts[frame, j] += [0.4, -0.3, 0.2]  # 0.5 m in one frame: 50 m/s in and out
    lt, rt = _stage2(_with(cap, pts), lm)
    assert lt.spikes == {"INDEX": 1} and rt.arms["right"].stats["spikes"] == 1
    assert any("1 one-frame spike" in w and "INDEX 1" in w for w in lt.warnings)
    # The path goes through the gap (interpolated inside, cut at an end), not the spike: within 2 cm of
    # the clean path everywhere.
    kept = _frames(rt)
    assert len(kept) == 93 - (frame in (0, 92))
    assert np.abs(_arm_points(clean, frames=kept) - _arm_points(rt)).max() < 0.02
    # Left alone (a threshold no spike reaches), it pulls the path far away.
    lt_raw, raw = _stage2(_with(cap, pts), lm, spike_speed_mps=1e4)
    assert lt_raw.spikes == {} and np.abs(_arm_points(raw) - _arm_points(clean)).max() > 0.1


def test_a_fast_straight_movement_is_not_a_spike():
    cap, lm = _load()
    j = cap.index("INDEX")
    pts = np.array(cap.points)
    pts[40:, j] += [0.3, 0.0, 0.0]  # a step: out fast, never back
    lt, _ = _stage2(_with(cap, pts), lm)
    assert lt.spikes == {}


def test_a_frozen_marker_is_reported_and_kept():
    cap, lm = _load()
    j = cap.index("STYLr")
    pts = np.array(cap.points)
    pts[10:80, j] = pts[10, j]  # 0.69 s exactly still while the arm moves
    lt, rt = _stage2(_with(cap, pts), lm, freeze_s=0.5)
    assert set(lt.frozen) == {"STYLr"} and lt.frozen["STYLr"] == pytest.approx(0.69)
    assert any("exactly still" in w and "STYLr 0.69 s (frames 10-79)" in w for w in lt.warnings)
    assert rt.arms["right"].stats["frames_used"] == 93  # kept
    assert _stage2(_with(cap, pts), lm)[0].frozen == {}  # shorter than 1 s


@pytest.mark.parametrize("n", [0, 1])
def test_zero_or_one_frame_is_an_input_error(n):
    cap, lm = _load()
    with pytest.raises(InputError, match=f"{n} frame"):
        _stage2(_with(cap, n=n), lm)


def test_two_frames_are_too_short_for_a_segment():
    cap, lm = _load()
    with pytest.raises(InputError, match="no path segment"):
        _stage2(_with(cap, n=2), lm)


# -- output folder names -----------------------------------------------------------------------


@pytest.mark.parametrize("stem", ["..", ".", ".dsmc", "../../etc/x", "/abs/path", "a\\b", "", "run.json",
                                  "summary.csv", "x" * 300, "ü" * 300, "a b\tc\n", "ünïcode", "a&b<i>"])
def test_safe_names_stay_inside_out(stem, tmp_path):
    name = safe_name(stem)
    assert name and "/" not in name and "\\" not in name and not name.startswith(".") and len(name) <= 121
    assert len(name.encode()) <= 201 and not any(ord(c) < 32 for c in name)
    assert name.lower() not in {"run.json", "summary.csv", "report.html"}
    assert (tmp_path / name).resolve().parent == tmp_path.resolve()


def test_folder_names_are_unique_and_unchanged_for_plain_stems():
    files = [(Path(p), Path(p).name) for p in ("a/take.bvh", "b/take.c3d", "c/walk.trc", "d/...trc", "e/_..trc",
                                               "f/Walk.bvh")]
    names = _folder_names(files)
    assert names[:3] == ["take_bvh", "take_c3d", "walk"]
    assert len({n.lower() for n in names}) == len(names) and all(not n.startswith(".") for n in names)


# -- dsmc run ----------------------------------------------------------------------------------


def _trc_rows(text: str) -> tuple[list[str], list[str]]:
    lines = text.splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.split(",")[0].strip().isdigit() and i > 3)
    return lines[:first], lines[first:]


def _trc_with(dest: Path, change=None, keep: int | None = None) -> Path:
    """A copy of the sample TRC, its data rows changed by ``change(rows, col_of)`` or cut to ``keep``."""
    head, rows = _trc_rows(TRC.read_text())
    names = head[3].split(",")
    cols = {n: i for i, n in enumerate(names) if n and i >= 2}

    def col_of(marker: str) -> int:
        return cols[marker]

    rows = [r.split(",") for r in rows]
    if change is not None:
        change(rows, col_of)
    if keep is not None:
        rows = rows[:keep]
    dest.write_text("\n".join(head + [",".join(r) for r in rows]) + "\n")
    return dest


def _spike(rows, col_of):
    c = col_of("INDEX")
    rows[40][c] = f"{float(rows[40][c]) + 400.0:.4f}"  # mm: 0.4 m in one frame


def _freeze(rows, col_of):
    c = col_of("STYLr")
    for r in rows[10:80]:
        r[c:c + 3] = rows[10][c:c + 3]


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return tmp_path_factory.mktemp("models")


@pytest.fixture(scope="module")
def batch(tmp_path_factory, models):
    tmp = tmp_path_factory.mktemp("adv")
    inp = tmp / "in"
    inp.mkdir()
    good = _trc_with(inp / "good.trc")
    _trc_with(inp / "spike.trc", _spike)
    _trc_with(inp / "frozen.trc", _freeze)
    _trc_with(inp / "one.trc", keep=1)
    _trc_with(inp / "empty.trc", keep=0)
    _trc_with(inp / "...trc")  # a stem of "..": its folder must stay inside --out
    out = tmp / "out"
    proc = dsmc("run", str(inp), "--out", str(out), "--models", str(models), *RUN,
                "--set", "landmarks.freeze_s=0.5")
    alone = tmp / "alone"
    solo = dsmc("run", str(good), "--out", str(alone), "--models", str(models), *RUN, "--set", "landmarks.freeze_s=0.5")
    return proc, out, solo, alone, tmp


def _metrics(out: Path, name: str) -> dict:
    return json.loads((out / name / "metrics.json").read_text())


def test_batch_mutated_files_fail_alone_or_warn(batch):
    proc, out, _, _, tmp = batch
    assert proc.returncode == 3, proc.stderr  # some failed, some succeeded
    assert "Traceback" not in proc.stderr and "internal error" not in proc.stderr
    rows = {r["capture"]: r for r in csv.DictReader((out / "summary.csv").open())}
    assert {"good", "spike", "frozen", "one", "empty"} <= set(rows) and len(rows) == 6
    for name in ("good", "spike", "frozen"):
        assert rows[name]["status"] == "ok", rows[name]
    for name in ("one", "empty"):
        assert rows[name]["status"] == "failed" and rows[name]["error"]
        assert "internal" not in rows[name]["error"]
        assert len([ln for ln in proc.stderr.splitlines() if ln.startswith("error: ") and f"{name}.trc:" in ln]) == 1
    assert "frame" in rows["one"]["error"]
    spike = _metrics(out, "spike")
    assert any("one-frame spike" in w and "INDEX 1" in w for w in spike["warnings"])
    assert spike["retarget"]["right"]["spikes"] == 1
    frozen = _metrics(out, "frozen")
    assert any("exactly still" in w and "STYLr" in w for w in frozen["warnings"])
    assert not any("spike" in w or "still" in w for w in _metrics(out, "good")["warnings"])


def test_batch_names_stay_inside_out(batch):
    _, out, _, _, tmp = batch
    dotted = [d for d in out.iterdir() if d.is_dir() and d.name not in {"good", "spike", "frozen", "one", "empty",
                                                                         ".dsmc"}]
    assert len(dotted) == 1 and dotted[0].name == "_." and (dotted[0] / "metrics.json").is_file()
    assert sorted(p.name for p in tmp.iterdir()) == ["alone", "in", "out"]  # nothing written beside out


def test_batch_good_file_gives_the_same_results_as_alone(batch):
    _, out, solo, alone, _ = batch
    assert solo.returncode == 0, solo.stderr
    a, b = _metrics(out, "good"), _metrics(alone, "good")
    assert a["status"] == b["status"] == "ok"
    assert a["results"] == b["results"] and a["warnings"] == b["warnings"] and a["retarget"] == b["retarget"]


def test_out_that_is_a_file_is_a_one_line_error(tmp_path, models):
    f = tmp_path / "results"
    f.write_text("not a folder")
    for cmd in (["run", str(TRC), "--models", str(models), *RUN], ["subsample", str(TRC), "--no-progress"],
                ["ingest", str(TRC), "--no-progress"]):
        proc = dsmc(*cmd, "--out", str(f))
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: --out:") and "not a folder" in lines[0], proc.stderr
    assert f.read_text() == "not a folder"


@pytest.mark.parametrize("override", ["track.dt=0", "track.kin_every=0", "subsample.tolerance_rel=-0.1",
                                      "retarget.reach_fraction=1.5", "learn.samples=0", "run.record_hz=1e9",
                                      "video.fps=0", "track.tracking.v_max=.nan"])
def test_bad_config_is_a_one_line_error_before_any_work(override, tmp_path):
    out = tmp_path / "out"
    proc = dsmc("run", str(TRC), "--out", str(out), "--models", str(tmp_path / "m"), *RUN, "--set", override)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: --set {override}: {override.split('=')[0]}:"), proc.stderr
    assert not out.exists() and not (tmp_path / "m").exists()  # nothing was made, nothing learned
