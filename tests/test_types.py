"""The canonical Capture: invariants, read-only arrays, a pickle-free, versioned save/load; the guarded .npz reader."""

from __future__ import annotations

import io
import json
import tracemalloc
import zipfile
import zlib

import numpy as np
import pytest
from dsmc_testutil import corrupt_deflate, cut_member_short

from pipeline.canonical import (
    MAX_NPZ_BYTES,
    Capture,
    Skeleton,
    Source,
    load_npz_safe,
    pack_steps,
    save_npz_atomic,
    unique_names,
    unpack_steps,
)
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


def _arrays() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    return {"a": rng.normal(size=(300, 7)).astype(np.float32), "t": np.arange(300) / 200.0,
            "f": np.asfortranarray(rng.normal(size=(20, 9))), "i": np.arange(-5, 5, dtype=np.int32), "s": np.float64(2.5)}


def test_npz_is_deflated_and_reads_back_exactly(tmp_path):
    arrays = _arrays()
    path = save_npz_atomic(tmp_path / "a.npz", arrays)
    with zipfile.ZipFile(path) as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_DEFLATED}
    back = load_npz_safe(path)
    assert set(back) == set(arrays)
    for k, a in arrays.items():
        assert back[k].dtype == a.dtype and back[k].shape == np.shape(a) and np.array_equal(back[k], a), k
        assert not back[k].flags.writeable
    with np.load(path, allow_pickle=False) as npz:  # numpy's own reader reads it too
        assert all(np.array_equal(npz[k], a) for k, a in arrays.items())
    np.savez(tmp_path / "stored.npz", **arrays)  # an uncompressed file (what older releases wrote) still reads
    assert all(np.array_equal(load_npz_safe(tmp_path / "stored.npz")[k], a) for k, a in arrays.items())


def _one_line_refusal(path, match: str) -> str:
    with pytest.raises(SchemaError, match=match) as e:
        load_npz_safe(path)
    assert str(path) in str(e.value) and "\n" not in str(e.value)
    return str(e.value)


def test_a_corrupt_or_cut_deflate_stream_is_one_schema_error(tmp_path):
    path = save_npz_atomic(tmp_path / "a.npz", _arrays())
    corrupt_deflate(path, "a.npy")
    with pytest.raises(zlib.error):  # what zlib itself says of it
        with zipfile.ZipFile(path) as zf:
            zf.read("a.npy")
    _one_line_refusal(path, "invalid block type")
    path = save_npz_atomic(tmp_path / "b.npz", _arrays())
    cut_member_short(path, "a.npy")
    _one_line_refusal(path, "not a readable .npz")


def test_a_member_declaring_more_than_the_limit_is_refused_before_inflating(tmp_path):
    path = tmp_path / "big.npz"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("a.npy", "w", force_zip64=True) as m:
            np.lib.format.write_array(m, np.zeros(10))
        zf.filelist[0].file_size = MAX_NPZ_BYTES + 1  # what the central directory declares (zip64)
    with zipfile.ZipFile(path) as zf:
        assert zf.getinfo("a.npy").file_size == MAX_NPZ_BYTES + 1
    _one_line_refusal(path, f"member a.npy declares {MAX_NPZ_BYTES + 1} bytes")


def test_a_stream_that_inflates_past_its_declared_size_is_never_inflated(tmp_path):
    """A member declaring 100 doubles whose deflate stream holds 64 MiB: reading stops at what it
    declares (well under 64 MiB allocated), and its CRC, of the whole stream, then fails."""
    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (100,)})
        with zf.open("a.npy", "w", force_zip64=True) as m:
            m.write(header.getvalue())
            for _ in range(64):
                m.write(bytes(1 << 20))
        info = zf.filelist[0]
        assert info.file_size == len(header.getvalue()) + (64 << 20) and info.compress_size < 1 << 20
        info.file_size = len(header.getvalue()) + 800
    tracemalloc.start()
    try:
        _one_line_refusal(path, "Bad CRC-32")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20, peak


def test_a_header_that_does_not_match_its_member_is_refused(tmp_path):
    path = tmp_path / "lie.npz"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("a.npy", "w", force_zip64=True) as m:
            np.lib.format.write_array_header_1_0(m, {"descr": "<f8", "fortran_order": False, "shape": (10**9,)})
            m.write(bytes(80))
    _one_line_refusal(path, r"header's \(1000000000,\) float64 is not the 80 bytes it holds")


def test_unique_names():
    names, notes = unique_names(["A", "A", "", "B", "A_2", " "])
    assert len(set(names)) == 6 and names[0] == "A" and names[4] == "A_2"
    assert len(notes) == 3


@pytest.mark.parametrize("scale", [1e-9, 1.0, 300.0, 1e5])
def test_packed_steps_give_back_the_rounded_values_exactly(scale):
    """pack_steps / unpack_steps: every order, every byte width (the scale sets how large the differences
    are), negative values too: exactly the nearest multiples of the step, per last-axis entry where asked."""
    rng = np.random.default_rng(5)
    x = np.cumsum(rng.normal(size=(200, 3, 2)), axis=0) * scale
    for order in range(4):
        for step in (1e-7, [1e-7, 1e-8]):
            planes = pack_steps(x, step, order)
            assert planes.dtype == np.uint8 and planes.shape[1:] == (6, 200) and planes.shape[0] in (1, 2, 4, 8)
            back = unpack_steps(planes, list(x.shape), step if isinstance(step, float) else list(step), order)
            steps = np.asarray(step, dtype=np.float64)
            np.testing.assert_array_equal(back, np.rint(x / steps) * steps)
    widths = {pack_steps(x, 1e-7, 2).shape[0] for x in (np.zeros((5, 1)), np.full((5, 1), 3e-5), np.full((5, 1), 1e-2),
                                                         np.full((5, 1), 1e2), np.array([[0.0], [4e8]]))}
    assert widths == {1, 2, 4, 8}


def test_packed_steps_refuse_what_they_cannot_hold():
    assert pack_steps(np.array([0.0, np.nan]), 1e-7) is None and pack_steps(np.array([0.0, 1e12]), 1e-7) is None
    assert pack_steps(np.zeros(0), 1e-7) is None
    planes = pack_steps(np.arange(12.0).reshape(4, 3), 1e-7)
    for args, match in (((planes, [4, 4], 1e-7, 2), "do not hold"), ((planes, [4, 3], 0.0, 2), "step"),
                        ((planes, [4, 3], 1e-7, 5), "order"), ((planes, "4x3", 1e-7, 2), "shape"),
                        ((planes.astype(np.int16), [4, 3], 1e-7, 2), "do not hold"),
                        ((planes, [4, 3], [1e-7, 1e-7], 2), "step")):
        with pytest.raises(ValueError, match=match):
            unpack_steps(*args)
