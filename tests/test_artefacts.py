"""Tampered artefacts: learned maps (.npz and JSON sidecar) and track.npz are refused with a clear error
and never used; a refused cached map is relearned into place; nothing is ever unpickled."""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from dsmc_testutil import ROOT, SAMPLES, corrupt_deflate, cut_member_short, dsmc

from pipeline import learn
from pipeline.canonical import TRACK_SCHEMA_VERSION, load_npz_safe, unpack_steps
from pipeline.config import LearnConfig
from pipeline.errors import InputError, SchemaError
from pipeline.grnn import GRNNRegressor

CFG = LearnConfig(samples=120)


class _Boom:
    """Unpickling this makes a folder: proof that an artefact was unpickled."""

    def __init__(self, sentinel: Path):
        self.sentinel = sentinel

    def __reduce__(self):
        return (os.mkdir, (str(self.sentinel),))


def _rewrite(path: Path, change) -> None:
    """Rewrite an .npz with ``change(arrays, meta)`` applied to its members and its JSON header."""
    arrays = {k: np.array(v) for k, v in load_npz_safe(path).items()}
    meta = json.loads(bytes(arrays["meta"]).decode())
    change(arrays, meta)
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def _pickled(path: Path, sentinel: Path) -> None:
    arrays = {k: np.array(v) for k, v in load_npz_safe(path).items()}
    arrays["evil"] = np.array([_Boom(sentinel)], dtype=object)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)  # numpy pickles an object array when saving


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _flip(path: Path) -> None:
    b = bytearray(path.read_bytes())
    b[len(b) // 2] ^= 0xFF  # inside a member: its CRC no longer matches
    path.write_bytes(bytes(b))


def _set(key, value):
    def change(arrays, meta):
        meta[key] = value
    return change


def _caller(key, value):
    def change(arrays, meta):
        meta["caller"][key] = value
    return change


def _array(name, fn):
    """``fn`` applied to a member's values (a packed member's unpacked, then stored as they come)."""
    def change(arrays, meta):
        how = meta.get("packed", {}).pop(name, None)
        arrays[name] = fn(arrays[name] if how is None else unpack_steps(arrays[name], **how))
    return change


def _nan_x(x):
    x = x.copy()
    x[3, 0] = np.nan
    return x


MAP_TAMPERS = {
    "truncated": _truncate,
    "bit flip": _flip,
    "not a zip": lambda p: p.write_bytes(b"definitely not an npz"),
    "empty file": lambda p: p.write_bytes(b""),
    "schema version": lambda p: _rewrite(p, _set("schema_version", 99)),
    "other schema": lambda p: _rewrite(p, _set("schema", "dsmc.track")),
    "other character": lambda p: _rewrite(p, _caller("character", "default")),
    "other key": lambda p: _rewrite(p, _caller("key", "0" * 16)),
    "other side": lambda p: _rewrite(p, _caller("side", "left")),
    "other dofs": lambda p: _rewrite(p, _caller("dof_names", ["a", "b"])),
    "no stats": lambda p: _rewrite(p, _caller("stats", None)),
    "NaN sample": lambda p: _rewrite(p, _array("X", _nan_x)),
    "rows dropped": lambda p: _rewrite(p, _array("Y", lambda y: y[:-5])),
    "header sizes": lambda p: _rewrite(p, _set("n_samples", 7)),
    "meta not JSON": lambda p: _rewrite(p, lambda a, m: None) or _rewrite_meta_bytes(p, b"\xff{not json"),
}


def _rewrite_meta_bytes(path: Path, blob: bytes) -> None:
    arrays = {k: np.array(v) for k, v in load_npz_safe(path).items()}
    arrays["meta"] = np.frombuffer(blob, dtype=np.uint8)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


@pytest.fixture(scope="module")
def pristine(paper, tmp_path_factory):
    d = tmp_path_factory.mktemp("maps")
    model, info = learn.load_or_learn(paper, CFG, d)
    return Path(info["path"]), model.X_.copy(), model.Y_.copy()


@pytest.fixture
def cache(pristine, tmp_path):
    path, X, Y = pristine
    shutil.copy(path, tmp_path / path.name)
    shutil.copy(path.with_suffix(".json"), tmp_path / path.with_suffix(".json").name)
    return tmp_path / path.name, X, Y


@pytest.mark.parametrize("how", sorted(MAP_TAMPERS))
def test_a_tampered_cached_map_is_refused_and_relearned(how, paper, cache):
    path, X, Y = cache
    MAP_TAMPERS[how](path)
    with pytest.raises(SchemaError) as e:  # a user handing this file in gets a one-line error
        learn.load_cached_map(path, paper, CFG)
    assert str(path) in str(e.value) and "\n" not in str(e.value)
    model, info = learn.load_or_learn(paper, CFG, path.parent)
    assert not info["cached"] and len(info["warnings"]) == 1
    assert info["warnings"][0].startswith(f"{path.name}: refused the cached map") and "relearning" in info["warnings"][0]
    assert np.array_equal(model.X_, X) and np.array_equal(model.Y_, Y)  # the same map, relearned into place
    again, info2 = learn.load_or_learn(paper, CFG, path.parent)
    assert info2["cached"] and info2["warnings"] == [] and np.array_equal(again.X_, X)


def test_a_pickled_member_is_never_unpickled(paper, cache, tmp_path):
    path, X, _ = cache
    sentinel = tmp_path / "unpickled"
    _pickled(path, sentinel)
    with pytest.raises(SchemaError):
        GRNNRegressor.load(path)
    model, info = learn.load_or_learn(paper, CFG, path.parent)
    assert not sentinel.exists()
    assert not info["cached"] and "refused" in info["warnings"][0] and np.array_equal(model.X_, X)


@pytest.mark.parametrize("how", ["truncated", "other stats", "not JSON", "missing"])
def test_a_tampered_sidecar_is_rewritten_from_the_map(how, paper, cache):
    path, X, _ = cache
    side = path.with_suffix(".json")
    good = json.loads(side.read_text())
    if how == "truncated":
        side.write_text(side.read_text()[:40])
    elif how == "other stats":
        side.write_text(json.dumps({**good, "stats": {"samples": 1}}))
    elif how == "not JSON":
        side.write_bytes(b"\x00\xff")
    else:
        side.unlink()
    model, info = learn.load_or_learn(paper, CFG, path.parent)
    assert info["cached"] and np.array_equal(model.X_, X)  # the sidecar is never what is used
    assert len(info["warnings"]) == 1 and side.name in info["warnings"][0]
    assert json.loads(side.read_text()) == good


def test_a_cache_entry_that_is_a_folder_is_an_error(paper, tmp_path):
    path = learn.model_path(paper, CFG, tmp_path)
    path.mkdir(parents=True)
    with pytest.raises(InputError, match="cannot write the learned map"):
        learn.load_or_learn(paper, CFG, tmp_path)


def test_nothing_is_ever_unpickled():
    """Every np.load in the package says allow_pickle=False, and no module imports pickle."""
    for f in (ROOT / "pipeline").rglob("*.py"):
        text = f.read_text()
        for m in re.finditer(r"np\.load\((.*)", text):
            assert "allow_pickle=False" in m.group(1), f"{f}: {m.group(0)}"
        assert not re.search(r"^\s*(import|from)\s+(c?pickle|dill|joblib|cloudpickle)\b", text, re.M), f
        assert "allow_pickle=True" not in text, f


# -- track.npz, as dsmc report reads it ----------------------------------------------------------


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("track")
    out = tmp / "out"
    proc = dsmc("run", str(SAMPLES / "pyomeca_markers.trc"), "--out", str(out), "--models", str(tmp / "models"),
                "--set", "learn.samples=1500", "--set", "video.enabled=false", "--set", "run.max_duration_s=2",
                "--no-progress")
    assert proc.returncode == 0, proc.stderr
    return out


def _drop(name):
    def change(arrays, meta):
        del arrays[name]
    return change


def _member(name, fn):
    """``fn`` applied to a member as stored."""
    def change(arrays, meta):
        arrays[name] = fn(arrays[name])
    return change


def _packed(name, key, value):
    def change(arrays, meta):
        meta["packed"][name][key] = value
    return change


def _nan_points(p):
    p = p.copy()
    p[1, 0] = np.nan
    return p


TRACK_TAMPERS = {
    "truncated": _truncate,
    "bit flip": _flip,
    "not a zip": lambda p: p.write_bytes(b"PK\x03\x04 but nothing else"),
    "meta not JSON": lambda p: _rewrite_meta_bytes(p, b"\xff{not json"),
    "meta a list": lambda p: _rewrite_meta_bytes(p, b"[1, 2]"),
    "schema version": lambda p: _rewrite(p, _set("schema_version", 1)),  # what releases before compression wrote
    "other schema": lambda p: _rewrite(p, _set("schema", "dsmc.grnn")),
    "corrupt deflate": lambda p: corrupt_deflate(p, "dsmc/q.npy"),
    "member cut short": lambda p: cut_member_short(p, "dsmc/body_poses.npy"),
    "missing array": lambda p: _rewrite(p, _drop("dsmc/end_right")),
    "missing targets": lambda p: _rewrite(p, _drop("targets/right/0/points")),
    "flat points": lambda p: _rewrite(p, _array("captured/right/0/points", lambda a: a.ravel())),
    "short end path": lambda p: _rewrite(p, _array("dsmc/end_right", lambda a: a[:-3])),
    "string array": lambda p: _rewrite(p, _array("dsmc/times", lambda a: a.astype(str))),
    "methods a list": lambda p: _rewrite(p, _set("methods", ["dsmc"])),
    "segments huge": lambda p: _rewrite(p, _set("segments", {"right": 10**9})),
    "segments a string": lambda p: _rewrite(p, _set("segments", "right")),
    "bad dof index": lambda p: _rewrite(p, _set("arm_dofs", {"right": [999]})),
    "packed a list": lambda p: _rewrite(p, _set("packed", [])),
    "packed shape": lambda p: _rewrite(p, _packed("dsmc/q", "shape", [3, 999])),
    "packed step": lambda p: _rewrite(p, _packed("dsmc/q", "step", -1.0)),
    "packed order": lambda p: _rewrite(p, _packed("dsmc/body_poses", "order", 9)),
    "packed planes cut": lambda p: _rewrite(p, _member("dsmc/tau", lambda a: a[:, :, :-1])),
    "packed planes float": lambda p: _rewrite(p, _member("dsmc/end_right", lambda a: a.astype(np.float32))),
}
# What the video reader (which draws bodies, not plots) also refuses.
VIDEO_TOO = {"truncated", "bit flip", "not a zip", "meta not JSON", "meta a list", "schema version", "other schema",
             "corrupt deflate", "member cut short",
             "missing array", "flat points", "short end path", "string array", "methods a list", "segments huge",
             "segments a string", "packed a list", "packed shape", "packed step", "packed order", "packed planes cut",
             "packed planes float"}


@pytest.mark.parametrize("how", sorted(TRACK_TAMPERS) + ["NaN points", "pickled"])
def test_a_tampered_track_npz_is_a_clean_input_error(how, run_dir, tmp_path):
    from pipeline.viz.plots import plot_capture
    from pipeline.viz.video import load_track

    folder = tmp_path / "pyomeca_markers"
    shutil.copytree(run_dir / "pyomeca_markers", folder)
    path = folder / "track.npz"
    sentinel = tmp_path / "unpickled"
    if how == "NaN points":
        _rewrite(path, _array("captured/right/0/points", _nan_points))
    elif how == "pickled":
        _pickled(path, sentinel)
    else:
        TRACK_TAMPERS[how](path)
    with pytest.raises(InputError) as e:
        plot_capture(folder)
    assert e.value.where == str(folder) and e.value.reason.startswith("track.npz") and "\n" not in str(e.value)
    if how == "schema version":
        assert e.value.reason.endswith(f"this code reads 2 and {TRACK_SCHEMA_VERSION}: an earlier release wrote "
                                       "it; dsmc run makes it again)")
    if how in VIDEO_TOO or how == "pickled":
        with pytest.raises(InputError) as e:
            load_track(folder)
        assert e.value.where == str(folder) and "track.npz" in e.value.reason
    assert not sentinel.exists()


def test_dsmc_report_refuses_one_tampered_capture_and_rebuilds_the_rest(run_dir, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(run_dir, out)
    shutil.copytree(out / "pyomeca_markers", out / "second")
    (out / "report.html").unlink()
    _rewrite(out / "second" / "track.npz", _set("schema_version", 7))
    proc = dsmc("report", str(out), "--no-video", "--no-progress")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {out / 'second'}: track.npz: schema version 7"), proc.stderr
    assert "1 of 2 capture(s)" in lines[0] and (out / "report.html").is_file()
