"""The canonical Capture: invariants, read-only arrays, and a pickle-free, versioned save/load."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from pipeline.canonical import Capture, Skeleton, Source, load_npz_safe, unique_names
from pipeline.errors import SchemaError


def _capture(t=5, p=3, skeleton=False) -> Capture:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(t, p, 3))
    valid = np.ones((t, p), bool)
    valid[1, 2] = False
    sk = None
    if skeleton:
        q = np.zeros((t, p, 4))
        q[..., 3] = 1.0
        sk = Skeleton(tuple(f"j{i}" for i in range(p)), np.arange(p) - 1, rng.normal(size=(p, 3)), q)
    src = Source("bvh", "x.bvh", "ab" * 32, "cm (inferred)", 0.01, "y", t, "test", {"joints": p})
    return Capture("x", tuple(f"j{i}" for i in range(p)), pts, valid, np.arange(t) / 100.0, 100.0, src, sk, ("w",))


def test_invariants_and_readonly():
    c = _capture()
    assert np.isnan(c.points[1, 2]).all() and not c.valid[1, 2]
    for a in (c.points, c.valid, c.time):
        assert not a.flags.writeable
        with pytest.raises(ValueError):
            a[0] = 0
    assert c.duration_s == pytest.approx(0.04)
    assert c.gap_fraction == pytest.approx(1 / 15)
    lo, hi = c.bbox()
    assert lo.shape == (3,) and np.all(lo <= hi)
    assert c.point("j1").shape == (5, 3)


def test_nan_points_become_gaps():
    pts = np.zeros((2, 1, 3))
    pts[0, 0, 1] = np.nan
    src = Source("csv", "a.csv", "0" * 64, "m", 1.0, "z", 2, "t")
    c = Capture("a", ("p",), pts, np.ones((2, 1), bool), [0.0, 0.1], 10.0, src)
    assert c.valid.tolist() == [[False], [True]]


@pytest.mark.parametrize(
    "kw",
    [
        {"time": [0.0, 0.0, 0.1, 0.2, 0.3]},
        {"time": [0.1, 0.2, 0.3, 0.4, 0.5]},
        {"rate_hz": 0.0},
        {"point_names": ("a", "a", "b")},
    ],
)
def test_rejects_inconsistent(kw):
    c = _capture()
    args = dict(name=c.name, point_names=c.point_names, points=c.points, valid=c.valid, time=c.time,
                rate_hz=c.rate_hz, source=c.source)
    args.update(kw)
    with pytest.raises(ValueError):
        Capture(**args)


@pytest.mark.parametrize("skeleton", [False, True])
def test_save_load_roundtrip(tmp_path, skeleton):
    c = _capture(skeleton=skeleton)
    path = c.save(tmp_path / "c.npz")
    back = Capture.load(path)
    assert back.equals(c)
    assert not back.points.flags.writeable
    assert [p.name for p in tmp_path.iterdir()] == ["c.npz"]  # no temporary file left behind
    with zipfile.ZipFile(path) as zf:
        assert all(not n.endswith(".pkl") for n in zf.namelist())


def test_schema_version_checked(tmp_path):
    c = _capture()
    meta = c.meta_json()
    meta["schema_version"] = 99
    np.savez(tmp_path / "v.npz", meta=np.frombuffer(json.dumps(meta).encode(), np.uint8),
             points=c.points, valid=c.valid, time=c.time)
    with pytest.raises(SchemaError, match="schema version 99"):
        Capture.load(tmp_path / "v.npz")
    np.savez(tmp_path / "n.npz", points=c.points)
    with pytest.raises(SchemaError, match="no metadata"):
        Capture.load(tmp_path / "n.npz")


def test_object_arrays_are_refused(tmp_path):
    np.savez(tmp_path / "o.npz", meta=np.array([{"a": 1}], dtype=object))
    with pytest.raises(SchemaError):
        load_npz_safe(tmp_path / "o.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(SchemaError):
        Capture.load(tmp_path / "junk.npz")


def test_unique_names():
    names, notes = unique_names(["A", "A", "", "B", "A_2", " "])
    assert len(set(names)) == 6 and names[0] == "A" and names[4] == "A_2"
    assert len(notes) == 3
