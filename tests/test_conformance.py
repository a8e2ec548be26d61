"""Two encodings of one truth: the same motion in different formats ingests to the same numbers."""

from __future__ import annotations

import numpy as np
import pytest
from dsmc_testutil import SAMPLES, shared_file

from pipeline.canonical import Capture
from pipeline.config import IngestConfig
from pipeline.formats import read_capture


def _bare(name: str) -> str:
    return name.rsplit(":", 1)[-1]


def _aligned(a: Capture, b: Capture) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Both captures' points on the names they share (subject prefixes ignored): ``(T, P, 3)`` each."""
    bmap = {_bare(n): i for i, n in enumerate(b.point_names)}
    shared = [(i, bmap[_bare(n)]) for i, n in enumerate(a.point_names) if _bare(n) in bmap]
    ia, ib = zip(*shared, strict=True)
    return a.points[:, list(ia)], b.points[:, list(ib)], [a.point_names[i] for i in ia]


def test_ktk_c3d_and_csv_are_the_same_serve():
    c3d = read_capture(SAMPLES / "ktk_kinematics_tennis_serve.c3d", IngestConfig())
    csv = read_capture(SAMPLES / "ktk_kinematics_tennis_serve.csv", IngestConfig())
    assert (c3d.n_frames, c3d.rate_hz) == (csv.n_frames, csv.rate_hz) == (1092, 50.0)
    pa, pb, names = _aligned(c3d, csv)
    assert len(names) == 39
    np.testing.assert_array_equal(np.isnan(pa), np.isnan(pb))
    # The C3D stores float32: agreement to its precision, in metres.
    np.testing.assert_allclose(pa, pb, atol=1e-6, equal_nan=True)
    np.testing.assert_allclose(c3d.time, csv.time, atol=1e-9)


def test_bvh_and_bvh_toolbox_world_positions_agree():
    bvh = read_capture(shared_file("bvh/misc/bvhtoolbox_walk01.bvh"), IngestConfig())
    pos = read_capture(shared_file("csv/bvhtoolbox_walk01_pos.csv"), IngestConfig(require_landmarks=False))
    assert bvh.n_frames == pos.n_frames == 101
    assert bvh.source.scale_to_m == pos.source.scale_to_m
    # bvh-toolbox names End Sites "<joint>_End" as we do; compare every joint they share.
    pa, pb, names = _aligned(bvh, pos)
    assert len(names) >= 19
    np.testing.assert_allclose(pa, pb, atol=1e-6)


@pytest.mark.parametrize("name", sorted(p.name for p in SAMPLES.iterdir() if p.suffix != ".md"))
def test_samples_survive_save_and_load(tmp_path, name):
    cap = read_capture(SAMPLES / name, IngestConfig())
    back = Capture.load(cap.save(tmp_path / f"{name}.npz"))
    assert back.equals(cap)
    assert np.isfinite(back.points[back.valid]).all()
    # Canonical frame: every sample body stands upright along +Z, feet near the floor or below the head.
    lo, hi = back.bbox()
    assert hi[2] - lo[2] > 0.3
