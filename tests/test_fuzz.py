"""Mutation fuzzing of every reader: each mutated real file ends in a valid Capture or one clean InputError.

Seeded loops (deterministic), a few examples per reader and mutation kind; each file is read in a
child process under the time and memory bounds of :func:`pipeline.fuzz.check_one`. The long run is
``python -m pipeline.fuzz --seconds 180``.
"""

from __future__ import annotations

import csv
import os
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from dsmc_testutil import SAMPLES, SHARED, dsmc

from pipeline import fuzz
from pipeline.canonical import Capture
from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError, ConfigError
from pipeline.formats.trc import read as _REAL_TRC_READ

#: Examples per (reader, mutation kind); the C3D reader costs a worker process per file.
EXAMPLES = {"bvh": 4, "c3d": 3, "trc": 4, "csv": 3, "mcap": 3, "tsv": 3}


@pytest.fixture(scope="module")
def seeds() -> dict[str, list[fuzz.Seed]]:
    by_fmt: dict[str, list[fuzz.Seed]] = {f: [] for f in fuzz.FORMATS}
    for s in fuzz.default_seeds():
        by_fmt[s.fmt].append(s)
    return by_fmt


def test_seeds_are_real_captures(seeds, tmp_path):
    assert all(seeds[f] for f in fuzz.FORMATS)
    for group in seeds.values():
        for s in group:
            p = tmp_path / Path(s.name).name
            p.write_bytes(s.data)
            out = fuzz.check_one(p)
            assert out.kind == "parsed", (s.name, out)


def test_mutations_are_deterministic(seeds):
    for fmt, group in seeds.items():
        for kind in fuzz.KINDS:
            a = fuzz.mutate(group[0].data, fmt, kind, fuzz.case_rng(7, 3))
            b = fuzz.mutate(group[0].data, fmt, kind, fuzz.case_rng(7, 3))
            assert a == b, (fmt, kind)
        assert fuzz.mutate(group[0].data, fmt, "flip", fuzz.case_rng(7, 3))[0] != group[0].data


@pytest.mark.parametrize("kind", fuzz.KINDS)
@pytest.mark.parametrize("fmt", fuzz.FORMATS)
def test_mutated_files_parse_or_fail_cleanly(fmt, kind, seeds, tmp_path):
    group = seeds[fmt]
    seen = []
    for i in range(EXAMPLES[fmt]):
        seed = group[i % len(group)]
        rng = fuzz.case_rng(fuzz.FORMATS.index(fmt) * 1000 + fuzz.KINDS.index(kind), i)
        out, path = fuzz.run_case(seed, kind, rng, tmp_path)
        assert not out.is_bug, f"{path.name} (case {i}, {seed.name}): {out.kind}: {out.detail}"
        seen.append(out.kind)
    if kind == "empty":
        assert set(seen) == {"error"}


# -- named cases: huge declared counts, non-finite numbers, encodings -------------------------------------
def _seed(seeds, fmt: str) -> bytes:
    return seeds[fmt][0].data


def _check(tmp_path: Path, name: str, data: bytes, **kw) -> fuzz.Outcome:
    p = tmp_path / name
    p.write_bytes(data)
    out = fuzz.check_one(p, **kw)
    assert not out.is_bug, f"{name}: {out.kind}: {out.detail}"
    return out


def test_huge_declared_counts(seeds, tmp_path):
    import re

    bvh = _seed(seeds, "bvh")
    for big in (b"999999999", b"9223372036854775808", b"1" + b"0" * 40):
        _check(tmp_path, "frames.bvh", re.sub(rb"Frames:\s*\d+", b"Frames: " + big, bvh))
    _check(tmp_path, "channels.bvh", bvh.replace(b"CHANNELS 3", b"CHANNELS 999999999", 1))
    trc = _seed(seeds, "trc").split(b"\n")
    trc[2] = b"100,100,999999999,999999999,mm,100,0,999999999"
    assert _check(tmp_path, "counts.trc", b"\n".join(trc)).kind == "parsed"
    trc[7] = b"999999999," + trc[7].split(b",", 1)[1]
    _check(tmp_path, "frame_no.trc", b"\n".join(trc))
    c3d = bytearray((SAMPLES / "ktk_kinematics_tennis_serve.c3d").read_bytes())
    for fmt, at, values in (("<H", 2, (65535,)), ("<2H", 6, (1, 65535)), ("<H", 4, (65535,)), ("<H", 16, (65535,))):
        bad = bytearray(c3d)
        struct.pack_into(fmt, bad, at, *values)
        _check(tmp_path, "header.c3d", bytes(bad))


def test_c3d_memory_limit_fails_cleanly(tmp_path):
    """The C3D worker's address-space limit: a tight one ends in a capture or a clean error, never a crash."""
    data = bytearray((SAMPLES / "ktk_kinematics_tennis_serve.c3d").read_bytes())
    p = tmp_path / "serve.c3d"
    p.write_bytes(data)
    struct.pack_into("<2H", data, 6, 1, 65535)  # declares 65535 frames (40 MB more than it holds)
    big = tmp_path / "declares_more.c3d"
    big.write_bytes(data)
    for mb in (128, 160, 256):
        cfg = IngestConfig(max_memory_mb=mb, c3d_timeout_s=8.0)
        for f in (p, big):
            out = fuzz.check_one(f, cfg=cfg)
            assert out.kind in fuzz.OUTCOMES, (mb, f.name, out)
    edge = SHARED / "c3d" / "edge" / "bad_parameter_section.c3d"  # ezc3d asks for 385 MiB: bad_alloc
    if edge.exists():
        out = fuzz.check_one(edge)
        assert out.kind == "error" and "ran out of memory" in out.detail, out
    # Below what the worker needs to start (about 100 MiB of address space: Python and numpy), the limit
    # itself is refused, naming the config key; below 64 MiB the config refuses it when it is made.
    out = fuzz.check_one(p, cfg=IngestConfig(max_memory_mb=64))
    assert "ConfigError" in out.detail and "ingest.max_memory_mb" in out.detail, out
    with pytest.raises(ConfigError, match="ingest.max_memory_mb"):
        IngestConfig(max_memory_mb=16)


def _dense_bvh(joints: int, frames: int) -> bytes:
    """A chain of one-channel joints whose motion values are all ``0``: 2 bytes a value in the file."""
    head = "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 3 Xposition Yposition Zposition\n"
    head += "".join(f"JOINT j{i}\n{{\nOFFSET 0 1 0\nCHANNELS 1 Zrotation\n" for i in range(joints))
    head += "End Site\n{\nOFFSET 0 1 0\n}\n" + "}\n" * (joints + 1)
    row = "0 " * (joints + 3) + "\n"
    return (head + f"MOTION\nFrames: {frames}\nFrame Time: 0.01\n" + row * frames).encode()


def test_dense_bvh_memory(tmp_path):
    """Each byte of such a file becomes 28 bytes of points and rotations, which Capture copies once
    more; forward kinematics runs in pieces of frames and the reader drops its intermediates, so the
    peak is about 55x the file beyond a fixed 50 MiB (it was about 115x)."""
    out = _check(tmp_path, "dense.bvh", _dense_bvh(100, 10_000))
    size = (tmp_path / "dense.bvh").stat().st_size
    assert out.kind == "parsed" and out.peak_bytes < fuzz.MEM_BASE + 60 * size, out


def test_text_encodings(seeds, tmp_path):
    for fmt in fuzz.TEXT_FORMATS:
        data = _seed(seeds, fmt)
        text = data.decode("utf-8")
        _check(tmp_path, f"u16.{fmt}", text.encode("utf-16"))
        _check(tmp_path, f"u16be.{fmt}", b"\xfe\xff" + text.encode("utf-16-be"))
        _check(tmp_path, f"bom.{fmt}", b"\xef\xbb\xbf" + data)
        _check(tmp_path, f"bad.{fmt}", data[:200] + b"\xff\xc3\x28\xed\xa0\x80" + data[200:])
        _check(tmp_path, f"latin1.{fmt}", data[:100] + "é°µ".encode("latin-1") + data[100:])


def test_wrong_extensions_and_garbage(seeds, tmp_path):
    for fmt, group in seeds.items():
        for other in fuzz.FORMATS:
            if other != fmt:
                assert _check(tmp_path, f"{fmt}_as.{other}", group[0].data).kind == "error"
        rng = np.random.default_rng(5)
        assert _check(tmp_path, f"junk.{fmt}", rng.bytes(4096)).kind == "error"


# -- the harness itself catches what it should --------------------------------------------------------------
def _fake_reader(monkeypatch, body):
    """The TRC reader as ``body``, then the real one (the forked child inherits the patch)."""
    import pipeline.formats.trc as trc

    monkeypatch.setattr(trc, "read", lambda path, cfg: body(path, cfg) or _REAL_TRC_READ(path, cfg))


def test_harness_reports_bugs(monkeypatch, seeds, tmp_path):
    p = tmp_path / "x.trc"
    p.write_bytes(_seed(seeds, "trc"))

    _fake_reader(monkeypatch, lambda path, cfg: {}["boom"])
    assert fuzz.check_one(p).kind == "exception"
    _fake_reader(monkeypatch, lambda path, cfg: time.sleep(30))
    assert fuzz.check_one(p, timeout_s=1.0).kind == "timeout"
    hold = []
    _fake_reader(monkeypatch, lambda path, cfg: hold.append(np.ones(fuzz.MEM_BASE // 4)))
    out = fuzz.check_one(p)
    assert out.kind == "memory", out
    _fake_reader(monkeypatch, lambda path, cfg: None)
    assert fuzz.check_one(p).kind == "parsed"

    def unnamed(path, cfg):
        raise CaptureFormatError("elsewhere.trc", "bad")

    _fake_reader(monkeypatch, unnamed)
    assert fuzz.check_one(p).kind == "bad-error"
    _fake_reader(monkeypatch, lambda path, cfg: os._exit(9))
    assert fuzz.check_one(p).kind == "crash"


# -- a batch with good and mutated files ----------------------------------------------------------------------
def _ingest(*args: str) -> subprocess.CompletedProcess:
    return dsmc("ingest", *args, "--no-progress", "--set", "ingest.require_landmarks=false", timeout=300)


def test_batch_ingest_isolates_mutated_files(seeds, tmp_path):
    inputs = tmp_path / "in"
    inputs.mkdir()
    good = []
    for fmt in fuzz.FORMATS:
        s = seeds[fmt][0]
        p = inputs / Path(s.name).name
        p.write_bytes(s.data)
        good.append(p)
    bad = {}
    for fmt, kind in (("bvh", "truncate"), ("c3d", "garbage"), ("trc", "flip"), ("csv", "encoding"), ("mcap", "truncate")):
        for i in range(20):  # the first mutation of this kind that the reader refuses
            data, ext = fuzz.mutate(seeds[fmt][0].data, fmt, kind, fuzz.case_rng(11, i))
            p = tmp_path / f"mutated_{kind}.{ext}"
            p.write_bytes(data)
            out = fuzz.check_one(p)
            if out.kind == "error":
                bad[p.rename(inputs / p.name)] = out.detail
                break
    assert len(bad) == 5

    out = tmp_path / "out"
    proc = _ingest(str(inputs), "--out", str(out))
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    rows = {Path(r["file"]).name: r for r in csv.DictReader((out / "summary.csv").open())}
    assert len(rows) == len(good) + len(bad)
    for p, reason in bad.items():
        r = rows[p.name]
        assert r["status"] == "failed" and r["error"].startswith(r["file"]) and reason in r["error"], r
        assert not (out / f"{p.name}.npz").exists()
    for p in good:
        assert rows[p.name]["status"] == "ok", rows[p.name]
        alone = tmp_path / f"alone_{p.name}"
        assert _ingest(str(p), "--out", str(alone)).returncode == 0
        assert Capture.load(out / f"{p.name}.npz").equals(Capture.load(alone / f"{p.name}.npz"))
