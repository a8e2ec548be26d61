"""C3D reader on real files (ezc3d and py-c3d, no mocks): shared data, the bundled sample, damaged copies."""

from __future__ import annotations

import functools
import json
import random
import struct
import sys
import time
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest
from dsmc_testutil import SAMPLES, ids, shared_file, shared_files

from pipeline.canonical import Capture
from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError, ConfigError
from pipeline.formats import read_capture
from pipeline.provenance import file_sha256

SAMPLE = SAMPLES / "ktk_kinematics_tennis_serve.c3d"
DEFAULT = IngestConfig()

# What MANIFEST.md says ezc3d 1.7.2 or py-c3d 0.6.0 read: file -> (reader, frames, points, Hz).
# None: no reader gets 3-D points out of it, so it must end in a clean CaptureFormatError.
EXPECTED: dict[str, tuple[str, int, int, float] | None] = {
    # arm_hand
    "ART-Human_hands_real_no6dof.c3d": ("ezc3d", 969, 61, 60.0),
    "ART-Human_real.c3d": ("ezc3d", 966, 63, 60.0),
    "ART-Human_tools_integer_6dofLimbs.c3d": ("ezc3d", 1162, 37, 60.0),
    "Xsens_Basketball.c3d": ("ezc3d", 774, 64, 120.0),
    "golfswing1.c3d": ("ezc3d", 513, 29, 107.5),
    "ktk_kinematics_racing_probing_radial_styloid_R.c3d": ("ezc3d", 140, 41, 69.5),
    "ktk_kinematics_racing_propulsion.c3d": ("ezc3d", 700, 41, 69.99),
    "ktk_kinematics_racing_static.c3d": ("ezc3d", 700, 41, 69.9),
    "ktk_kinematics_tennis_serve.c3d": ("ezc3d", 1092, 39, 50.0),
    # gait
    "Biogesta_marche281.c3d": ("ezc3d", 961, 29, 240.0),
    "Codamotion_gaitwands_19970212.c3d": ("ezc3d", 512, 24, 200.0),
    "MAC_Sample_Jump2.c3d": ("ezc3d", 264, 51, 120.0),
    "MAC_Walk1.c3d": ("ezc3d", 151, 49, 60.0),
    "MAC_newwalk.c3d": ("ezc3d", 360, 25, 60.0),
    "Qualisys_Capture0002.c3d": ("ezc3d", 661, 18, 240.0),
    "Qualisys_Walking_Hybrid_1_1.c3d": ("ezc3d", 672, 25, 240.0),
    "Vicon370_gait-pig-nz.c3d": ("ezc3d", 301, 85, 120.0),
    "Vicon370_gait-raw.c3d": ("ezc3d", 142, 27, 50.0),
    "Vicon_Nexus_analogfpscale04.c3d": ("ezc3d", 397, 17, 120.0),
    "Vicon_VER4C3D.c3d": ("ezc3d", 281, 18, 60.0),
    "ezc3d_BTS.c3d": ("ezc3d", 675, 22, 100.0),
    # No POINTs: the 21 segment origins of the ROTATION group become the points.
    "ezc3d_C3DRotationExample.c3d": ("ezc3d", 340, 21, 85.0),
    "ezc3d_Optotrak.c3d": ("ezc3d", 29, 54, 30.0),
    "ezc3d_Qualisys.c3d": ("ezc3d", 340, 55, 200.0),
    "ktk_kinematics_basket_sprint.c3d": ("ezc3d", 3678, 26, 120.0),
    # format variants: Intel / DEC through ezc3d, SGI-MIPS through the py-c3d fallback
    "sample01_Eb015pi.c3d": ("ezc3d", 450, 26, 50.0),
    "sample01_Eb015pr.c3d": ("ezc3d", 450, 26, 50.0),
    "sample01_Eb015vi.c3d": ("ezc3d", 450, 26, 50.0),
    "sample01_Eb015vr.c3d": ("ezc3d", 450, 26, 50.0),
    "sample01_Eb015si.c3d": ("py-c3d", 450, 26, 50.0),
    "sample01_Eb015sr.c3d": ("py-c3d", 450, 26, 50.0),
    "sample02_dec_int.c3d": ("ezc3d", 89, 36, 50.0),
    "sample02_dec_real.c3d": ("ezc3d", 89, 36, 50.0),
    "sample02_pc_int.c3d": ("ezc3d", 89, 36, 50.0),
    "sample02_pc_real.c3d": ("ezc3d", 89, 36, 50.0),
    "sample02_sgi_int.c3d": ("py-c3d", 89, 36, 50.0),
    "sample02_sgi_real.c3d": ("py-c3d", 89, 36, 50.0),
    # edge cases
    # ezc3d asks for ~12 GiB on this file (above ingest.max_memory_mb); py-c3d reads it.
    "BKINtechnologies_KINARM_custom_groups.c3d": ("py-c3d", 5065, 2, 1000.0),
    # ezc3d steps through these with no analog samples between frames (6 are stored): py-c3d instead.
    "BTS_dynamic_missing_point_rate.c3d": ("py-c3d", 296, 34, 100.0),
    "BTS_type1_no_analog_rate.c3d": ("py-c3d", 296, 28, 100.0),
    "MACsample_nonstandard_names.c3d": None,
    "MegaWin_point_rate_1Hz.c3d": None,
    "MotionMonitor_blank_labels.c3d": ("ezc3d", 840, 8, 140.0),
    "NaturalPoint_Facial-Sing_missing_groups.c3d": None,
    "Peak_FP1_no_force_platform_group.c3d": ("ezc3d", 480, 8, 60.0),
    "Phoenix_Dance_data_start_0.c3d": ("py-c3d", 499, 40, 65.05),
    "Phoenix_golfswing_data_start_0.c3d": ("py-c3d", 514, 29, 107.5),
    "SIMI_basketball_residual_minus1.c3d": ("ezc3d", 34, 22, 25.0),
    "SIMI_giant_duplicate_labels.c3d": ("ezc3d", 355, 29, 50.0),
    "SIMI_golf_residual_minus1.c3d": ("ezc3d", 137, 21, 200.0),
    "bad_parameter_section.c3d": None,
    "bigparlove_data_start_188.c3d": ("ezc3d", 323, 205, 200.0),
    "evart_fp_type3_6channels.c3d": ("ezc3d", 243, 22, 60.0),
    "ezc3d_FP_Type3_tiny.c3d": ("ezc3d", 2, 34, 250.0),
    "ktk_duplicate_labels.c3d": ("ezc3d", 1050, 48, 100.0),
    "ktk_kinematics_tennis_serve_nan.c3d": ("ezc3d", 1092, 39, 50.0),
    "phasespace_no_parameters.c3d": ("py-c3d", 701, 40, 30.0),
    "sample08_TESTAPI.c3d": ("ezc3d", 450, 26, 50.0),
    "sample08_TESTBPI.c3d": ("ezc3d", 450, 26, 50.0),
    "sample08_TESTCPI.c3d": ("ezc3d", 450, 26, 50.0),
    "sample08_TESTDPI.c3d": ("ezc3d", 450, 26, 50.0),
    "sample14_analog_out_of_order.c3d": ("ezc3d", 186, 14, 50.0),
    "sample21_wrong_rates.c3d": ("ezc3d", 574, 14, 60.0),
}

SHARED_C3D = shared_files("c3d/**/*.c3d")


@functools.cache
def _read(path: Path, cfg: IngestConfig) -> Capture | CaptureFormatError:
    """One parse per file and config for the whole module (a Capture is immutable)."""
    try:
        return read_capture(path, cfg)
    except CaptureFormatError as exc:
        return exc


def _capture(path: Path, cfg: IngestConfig = DEFAULT) -> Capture:
    got = _read(path, cfg)
    if isinstance(got, CaptureFormatError):
        raise AssertionError(f"expected a capture, got: {got}")
    return got


def _error(path: Path, cfg: IngestConfig = DEFAULT) -> CaptureFormatError:
    got = _read(path, cfg)
    assert isinstance(got, CaptureFormatError), f"expected a CaptureFormatError, got a capture of {path.name}"
    return got


def _edge(name: str) -> Path:
    return shared_file(f"c3d/edge/{name}")


def _median_speed(cap: Capture) -> float | None:
    """Median speed in m/s of the markers between valid consecutive samples (None if there is none)."""
    step = np.linalg.norm(np.diff(cap.points, axis=0), axis=2) * cap.rate_hz
    step = step[np.isfinite(step)]
    return float(np.median(step)) if step.size else None


def _head_above_feet(cap: Capture, head: list[str], feet: list[str]) -> float:
    """Median over frames of (mean head height - mean feet height), metres along +Z."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # frames where every head or foot marker is a gap
        h = np.nanmean(np.stack([cap.point(n)[:, 2] for n in head]), axis=0)
        f = np.nanmean(np.stack([cap.point(n)[:, 2] for n in feet]), axis=0)
    return float(np.nanmedian(h - f))


# -- every shared file: a correct parse or a clean error -------------------------------------------
@pytest.mark.shared
@pytest.mark.parametrize("path", SHARED_C3D, ids=ids(SHARED_C3D))
def test_every_shared_c3d_parses_correctly_or_fails_cleanly(path: Path) -> None:
    got = _read(path, DEFAULT)  # anything but a Capture or a CaptureFormatError propagates and fails the test
    expected = EXPECTED.get(path.name, "unlisted")
    if isinstance(got, CaptureFormatError):
        assert expected is None or expected == "unlisted", f"{path.name} should parse: {got}"
        assert "\n" not in str(got) and str(got).startswith(str(path))
        return
    assert expected is not None, f"{path.name} should fail cleanly, read by {got.source.reader}"
    if expected == "unlisted":
        return
    reader, frames, points, rate = expected
    assert (got.n_frames, got.n_points) == (frames, points)
    assert got.rate_hz == pytest.approx(rate, rel=1e-3)
    assert got.source.reader.split()[0] == reader
    assert got.source.format == "c3d" and got.source.file == path.name
    assert len(set(got.point_names)) == got.n_points and all(got.point_names)
    assert np.isfinite(got.points[got.valid]).all() and np.isnan(got.points[~got.valid]).all()
    assert got.time[0] == 0.0 and got.time[-1] == pytest.approx((frames - 1) / got.rate_hz)
    json.dumps(got.source.to_json())  # provenance must be JSON-serialisable
    speed = _median_speed(got)
    assert speed is None or speed < 5.0, f"median marker speed {speed:.1f} m/s: frames garbled or units wrong"


@pytest.mark.shared
def test_expected_table_names_real_files() -> None:
    names = {p.name for p in SHARED_C3D}
    if not names:
        pytest.skip("shared data not available")
    assert set(EXPECTED) <= names, sorted(set(EXPECTED) - names)


# -- the bundled tennis serve (no ../shared needed) -------------------------------------------------
def test_tennis_serve_sample() -> None:
    start = time.perf_counter()
    cap = read_capture(SAMPLE, DEFAULT)
    elapsed = time.perf_counter() - start
    assert (cap.n_frames, cap.n_points, cap.rate_hz) == (1092, 39, 50.0)
    src = cap.source
    assert (src.units, src.scale_to_m, src.up_axis, src.frames_in_file) == ("m", 1.0, "z", 1092)
    assert src.reader.startswith("ezc3d ") and src.sha256 == file_sha256(SAMPLE)
    assert src.extra["processor"] == "intel" and src.extra["analog_channels"] == 0
    assert src.extra["first_frame"] == 1 and src.extra["label_source"] == "POINT:LABELS"
    assert src.extra["gaps"] == {"negative_residual": 0, "non_finite": 0, "zero_xyz": 0}
    assert cap.warnings == ()
    wrist = cap.point("Derrick:RWRA")
    extent = np.nanmax(wrist, axis=0) - np.nanmin(wrist, axis=0)
    np.testing.assert_allclose(extent, [0.65, 2.0, 1.3], atol=0.03)
    head = ["Derrick:LFHD", "Derrick:RFHD", "Derrick:LBHD", "Derrick:RBHD"]
    assert _head_above_feet(cap, head, ["Derrick:LTOE", "Derrick:RTOE", "Derrick:LHEE", "Derrick:RHEE"]) > 1.3
    assert elapsed < 3.0, f"{elapsed:.2f} s for a 670 KiB file"


@pytest.mark.shared
def test_tennis_serve_shared_copy_is_the_same_capture() -> None:
    assert _capture(shared_file("c3d/arm_hand/ktk_kinematics_tennis_serve.c3d")).equals(read_capture(SAMPLE))


@pytest.mark.shared
def test_nan_gaps_are_invalid() -> None:
    cap = _capture(_edge("ktk_kinematics_tennis_serve_nan.c3d"))
    gaps = cap.source.extra["gaps"]
    assert gaps["non_finite"] == int((~cap.valid).sum()) > 0
    assert 1.0 - cap.gap_fraction == pytest.approx(0.9966, abs=5e-4)


def test_config_overrides_units_axis_and_rate() -> None:
    cfg = IngestConfig(units="mm", up_axis="y", rate_hz=100.0)
    cap = read_capture(SAMPLE, cfg)
    ref = read_capture(SAMPLE)
    assert (cap.source.units, cap.source.scale_to_m, cap.source.up_axis) == ("mm (config)", 0.001, "y")
    assert cap.source.extra["up_axis_source"] == "config" and cap.rate_hz == 100.0
    assert any("replaced by 100 Hz" in w for w in cap.warnings)
    # Y up -> Z up is (x, y, z) -> (x, -z, y); the scale is 1/1000.
    r = ref.points[ref.valid]
    np.testing.assert_allclose(cap.points[cap.valid], np.c_[r[:, 0], -r[:, 2], r[:, 1]] / 1000.0)


def test_missing_rate_asks_for_ingest_rate_hz(tmp_path: Path) -> None:
    data = bytearray(SAMPLE.read_bytes())
    struct.pack_into("<f", data, 20, 0.0)  # the header's frame rate
    at = data.index(b"RATE", 512) + len(b"RATE") + 4  # POINT:RATE's value: after offset, type, dims
    assert struct.unpack_from("<f", data, at)[0] == 50.0
    struct.pack_into("<f", data, at, 0.0)
    path = tmp_path / "no_rate.c3d"
    path.write_bytes(bytes(data))
    with pytest.raises(CaptureFormatError, match="ingest.rate_hz"):
        read_capture(path)
    assert read_capture(path, IngestConfig(rate_hz=50.0)).rate_hz == 50.0


def test_labels2_continue_labels_and_coordinates_keep_their_order(tmp_path: Path) -> None:
    """A file written by ezc3d with 300 points: the labels past 255 live in POINT:LABELS2."""
    ezc3d = pytest.importorskip("ezc3d")
    n_points, n_frames = 300, 5
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100]
    c["parameters"]["POINT"]["UNITS"]["value"] = ["m"]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(f"M{i:03d}" for i in range(n_points))
    raw = np.ones((4, n_points, n_frames))
    raw[:3] = np.arange(3 * n_points * n_frames, dtype=float).reshape(3, n_points, n_frames) + 1.0
    c["data"]["points"] = raw
    path = tmp_path / "many_points.c3d"
    c.write(str(path))
    cap = read_capture(path)
    assert cap.point_names == tuple(f"M{i:03d}" for i in range(n_points))
    assert cap.source.extra["label_source"] == "POINT:LABELS+LABELS2"
    assert (cap.source.units, cap.rate_hz) == ("m", 100.0)
    np.testing.assert_allclose(cap.points, raw[:3].transpose(2, 1, 0), rtol=1e-6)  # (T, P, 3), Z up


# -- fallbacks, processor types, odd files ---------------------------------------------------------
@pytest.mark.shared
@pytest.mark.parametrize("name", ["Phoenix_Dance_data_start_0.c3d", "Phoenix_golfswing_data_start_0.c3d"])
def test_phoenix_files_read_through_the_py_c3d_fallback(name: str) -> None:
    cap = _capture(_edge(name))
    assert cap.source.reader.startswith("py-c3d ")
    assert any("py-c3d fallback" in w and "OFFSET parameter is not an INT" in w for w in cap.warnings)


@pytest.mark.shared
def test_phasespace_without_parameters_falls_back_to_py_c3d() -> None:
    cap = _capture(_edge("phasespace_no_parameters.c3d"))
    assert (cap.n_frames, cap.n_points, cap.rate_hz) == (701, 40, 30.0)
    assert cap.source.reader.startswith("py-c3d ")
    assert any("fallback" in w and "no points" in w for w in cap.warnings)
    assert cap.source.units == "mm (assumed)" and any("assumed mm" in w for w in cap.warnings)
    assert any("header's frame rate" in w for w in cap.warnings)


@pytest.mark.shared
def test_processor_types_agree() -> None:
    """The same trial stored as Intel, DEC and SGI/MIPS, integer and float, reads the same."""
    folder = "c3d/format_variants"
    for names, tol_m in (
        (["sample01_Eb015pi", "sample01_Eb015pr", "sample01_Eb015vi", "sample01_Eb015vr",
          "sample01_Eb015si", "sample01_Eb015sr"], 1e-6),
        (["sample02_pc_int", "sample02_pc_real", "sample02_dec_int", "sample02_dec_real",
          "sample02_sgi_int", "sample02_sgi_real"], 5e-4),  # one integer step (0.28 mm) apart
    ):
        caps = [_capture(shared_file(f"{folder}/{n}.c3d")) for n in names]
        processors = [c.source.extra["processor"] for c in caps]
        assert processors == ["intel", "intel", "dec", "dec", "mips", "mips"]
        ref = caps[0]
        for cap in caps[1:]:
            assert cap.point_names == ref.point_names and np.array_equal(cap.valid, ref.valid)
            np.testing.assert_allclose(cap.points[cap.valid], ref.points[ref.valid], atol=tol_m)


@pytest.mark.shared
def test_mips_file_that_no_reader_takes_fails_cleanly() -> None:
    err = _error(_edge("MACsample_nonstandard_names.c3d"))
    assert "MIPS" in str(err) and "py-c3d" in str(err)


@pytest.mark.shared
@pytest.mark.parametrize(
    "name", ["SIMI_basketball_residual_minus1.c3d", "SIMI_giant_duplicate_labels.c3d", "SIMI_golf_residual_minus1.c3d"]
)
def test_simi_negative_residuals_are_all_gaps(name: str) -> None:
    cap = _capture(_edge(name))
    assert cap.gap_fraction == 1.0 and cap.bbox() is None
    assert cap.source.extra["gaps"]["negative_residual"] == cap.n_frames * cap.n_points
    assert any("every residual is negative" in w for w in cap.warnings)
    assert cap.source.units == "mm (assumed)"


@pytest.mark.shared
@pytest.mark.parametrize(
    "name, renamed",
    [
        ("SIMI_giant_duplicate_labels.c3d", "100000_2"),
        ("ktk_duplicate_labels.c3d", "MTTETE_2"),
        ("sample21_wrong_rates.c3d", "RTHI_2"),
        ("BTS_dynamic_missing_point_rate.c3d", "c7_2"),
        ("MotionMonitor_blank_labels.c3d", "unnamed_1"),
    ],
)
def test_duplicate_and_blank_labels_become_unique_with_a_warning(name: str, renamed: str) -> None:
    cap = _capture(_edge(name))
    assert len(set(cap.point_names)) == cap.n_points and renamed in cap.point_names
    assert any("duplicate" in w or "blank" in w for w in cap.warnings)


@pytest.mark.shared
def test_units_from_point_units() -> None:
    assert _capture(_edge("Peak_FP1_no_force_platform_group.c3d")).source.units == "m"  # 'mete'
    bts = _capture(_edge("BTS_dynamic_missing_point_rate.c3d"))
    assert bts.source.units == "mm (assumed)" and bts.source.scale_to_m == 0.001
    assert "the file states no units; assumed mm" in bts.warnings
    assert _capture(shared_file("c3d/gait/ezc3d_Qualisys.c3d")).source.scale_to_m == 0.001


@pytest.mark.shared
def test_analog_only_file_has_no_points() -> None:
    err = _error(_edge("MegaWin_point_rate_1Hz.c3d"))
    assert "no 3-D points" in str(err)


@pytest.mark.shared
def test_rotation_only_file_gives_segment_origins() -> None:
    cap = _capture(shared_file("c3d/gait/ezc3d_C3DRotationExample.c3d"))
    assert cap.source.extra["content"] == "rotation origins"
    assert cap.source.extra["label_source"] == "ROTATION:LABELS"
    assert {"r_hand_4X4", "l_hand_4X4", "head_4X4", "pelvis_4X4"} <= set(cap.point_names)
    assert 0.0 < cap.gap_fraction < 0.1  # worldbody sits at the origin (a gap), a few poses are NaN
    assert _head_above_feet(cap, ["head_4X4"], ["l_foot_4X4", "r_foot_4X4"]) > 1.3


@pytest.mark.shared
def test_fewer_frames_than_declared_are_read_with_a_warning() -> None:
    cap = _capture(shared_file("c3d/gait/ezc3d_Optotrak.c3d"))
    assert cap.n_frames == 29 and cap.source.frames_in_file == 1149
    assert any("declares 1149 frames but holds 29" in w for w in cap.warnings)


@pytest.mark.shared
def test_a_parser_that_would_garble_frames_is_not_trusted() -> None:
    """ezc3d reads these BTS files with no analog samples between frames; py-c3d gets the stride right."""
    for name in ("BTS_type1_no_analog_rate.c3d", "BTS_dynamic_missing_point_rate.c3d"):
        cap = _capture(_edge(name))
        assert cap.source.reader.startswith("py-c3d ")
        assert any("garbling every frame after the first" in w for w in cap.warnings)
        assert _median_speed(cap) < 3.0  # people walking, not markers jumping about


@pytest.mark.shared
def test_analog_rate_that_misstates_the_frame_stride_is_corrected() -> None:
    """evart: ANALOG:RATE / POINT:RATE = 16.7 but the header and file size say 17 analog samples per frame."""
    cap = _capture(_edge("evart_fp_type3_6channels.c3d"))
    assert cap.source.reader.startswith("ezc3d ")
    assert any("read as if ANALOG:RATE were 1020 Hz" in w for w in cap.warnings)
    assert _median_speed(cap) < 3.0
    assert _head_above_feet(cap, ["RSHO", "LSHO"], ["RANK", "LANK"]) > 1.0


@pytest.mark.shared
@pytest.mark.parametrize(
    "rel, head, feet, up, source",
    [
        # Y_SCREEN '+Y' is a display hint here: ART stores Z up, the head/feet markers prove it.
        ("arm_hand/ART-Human_hands_real_no6dof.c3d", ["Human4:HEAD"], ["Human4:LFOO", "Human4:RFOO"], "z",
         "head/feet markers"),
        ("arm_hand/ART-Human_real.c3d", ["Human1:HEAD"], ["Human1:LFOO", "Human1:RFOO"], "z", "head/feet markers"),
        # Y_SCREEN '+Y' is right for this BTS file.
        ("gait/ezc3d_BTS.c3d", ["c7"], ["r heel", "l heel"], "y", "POINT:Y_SCREEN '+Y'"),
        ("arm_hand/Xsens_Basketball.c3d", ["pTopOfHead"], ["pRightToe", "pLeftToe"], "z", "POINT:Y_SCREEN '+Z'"),
        ("gait/MAC_Walk1.c3d", ["THEA"], ["RHEE", "LHEE"], "z", "POINT:Y_SCREEN '+Z'"),
        # Y_SCREEN '-Z': the axis counts, not its sign (the body is upright along +Z).
        ("gait/ezc3d_Qualisys.c3d", ["L_HDF", "R_HDF"], ["L_FCC", "R_FCC"], "z", "POINT:Y_SCREEN '-Z'"),
        ("gait/Biogesta_marche281.c3d", ["C7"], ["MT1G", "MT1D"], "z", "C3D convention (Z up)"),
        # No screen hint, no head data: the pelvis markers show this BTS lab is Y up.
        ("edge/BTS_type1_no_analog_rate.c3d", ["RASI", "LASI"], ["RMET", "LMET"], "y", "pelvis/feet markers"),
    ],
)
def test_bodies_are_upright_after_conversion(rel: str, head: list[str], feet: list[str], up: str, source: str) -> None:
    cap = _capture(shared_file(f"c3d/{rel}"))
    assert (cap.source.up_axis, cap.source.extra["up_axis_source"]) == (up, source)
    assert _head_above_feet(cap, head, feet) > (0.7 if source.startswith("pelvis") else 1.2)
    if source.endswith("/feet markers"):
        assert any("gives" in w and f"using {up.upper()} up" in w for w in cap.warnings)


@pytest.mark.shared
def test_a_doubtful_up_axis_is_reported() -> None:
    """c3d.org says Phoenix files are not Z up, although Y_SCREEN says '+Z': no labels prove it, so warn."""
    cap = _capture(shared_file("c3d/arm_hand/golfswing1.c3d"))
    assert cap.source.up_axis == "z"
    assert any("spread" in w and "ingest.up_axis" in w for w in cap.warnings)


# -- crashes, corruption, hostile sizes -------------------------------------------------------------
@pytest.mark.shared
def test_bad_parameter_section_fails_cleanly() -> None:
    err = _error(_edge("bad_parameter_section.c3d"))
    assert "corrupt" in str(err) or "crash" in str(err)


def _patched_sample(tmp_path: Path, marker: bytes, skip: int, value: int) -> Path:
    """The sample with one byte of its parameter section set: ``skip`` bytes after ``marker``."""
    data = bytearray(SAMPLE.read_bytes())
    at = data.index(marker) + len(marker) + skip
    assert 512 < at < 8 * 512  # inside the parameter section
    data[at] = value
    out = tmp_path / f"patched_{marker.decode()}_{value}.c3d"
    out.write_bytes(bytes(data))
    return out


def test_strict_rejection_then_ignore_bad_formatting(tmp_path: Path) -> None:
    """MANUFACTURER:SOFTWARE's record offset made negative: strict ezc3d refuses, the lenient mode reads."""
    path = _patched_sample(tmp_path, b"SOFTWARE", 1, 255)
    cap = read_capture(path)
    ref = read_capture(SAMPLE)
    assert cap.source.reader.endswith("(ignore_bad_formatting)") and cap.point_names == ref.point_names
    np.testing.assert_array_equal(cap.points, ref.points)
    assert any("strict mode" in w for w in cap.warnings)
    assert "SOFTWARE" in cap.source.extra["parameter_issue"]


def test_crash_then_py_c3d_fallback(tmp_path: Path) -> None:
    """ezc3d 1.7.2 segfaults when a group's description length overruns its record; py-c3d copes."""
    path = _patched_sample(tmp_path, b"FORCE_PLATFORM", 2, 255)
    cap = read_capture(path)
    assert (cap.n_frames, cap.n_points) == (1092, 39)
    np.testing.assert_array_equal(cap.points, read_capture(SAMPLE).points)
    if cap.source.reader.startswith("py-c3d"):
        assert any("crashed (SIGSEGV)" in w for w in cap.warnings)
    else:  # only an ezc3d other than 1.7.2 may have learnt to read it
        assert not cap.source.reader.startswith("ezc3d 1.7.2"), "ezc3d 1.7.2 was expected to crash here"


def test_crash_without_a_fallback_is_a_clean_error(tmp_path: Path) -> None:
    """POINT:DATA_START claiming 158 dimensions: ezc3d 1.7.2 segfaults, py-c3d gives up."""
    path = _patched_sample(tmp_path, b"DATA_START", 3, 158)
    with pytest.raises(CaptureFormatError) as info:
        read_capture(path)
    assert "crash" in str(info.value) or "corrupt" in str(info.value)
    with pytest.raises(CaptureFormatError, match="c3d_fallback"):
        read_capture(_patched_sample(tmp_path, b"FORCE_PLATFORM", 2, 255), IngestConfig(c3d_fallback=False))


def test_truncated_copies_fail_cleanly_or_read_what_they_hold(tmp_path: Path) -> None:
    data = SAMPLE.read_bytes()
    ref = read_capture(SAMPLE)
    frame_bytes = 39 * 4 * 4
    data_at = 7 * 512  # the header's data start is block 8
    cuts = [0, 1, 100, 511, 512, 515, 1000, 3000, data_at, data_at + 100, data_at + frame_bytes * 10 + 7,
            len(data) // 2, len(data) - frame_bytes, len(data) - 1]
    for cut in cuts:
        path = tmp_path / f"cut_{cut}.c3d"
        path.write_bytes(data[:cut])
        try:
            cap = read_capture(path)
        except CaptureFormatError as exc:
            assert "\n" not in str(exc)
            continue
        held = (cut - data_at) // frame_bytes
        assert cap.n_frames == held and cap.source.frames_in_file == 1092, cut
        assert any(f"holds {held} complete" in w for w in cap.warnings)
        np.testing.assert_array_equal(cap.points, ref.points[:held])
    # Cut at a whole frame, the data left parse as the first frames of the full capture.
    assert read_capture(tmp_path / f"cut_{len(data) - frame_bytes}.c3d").n_frames == 1091


def _tiny_c3d(points: int, last_frame: int, frames_param: float | None) -> bytes:
    """A 1 KiB Intel C3D: header, one parameter block (POINT:USED, optional float POINT:FRAMES), no data."""
    header = bytearray(512)
    header[0], header[1] = 2, 0x50
    struct.pack_into("<5H", header, 2, points, 0, 1, last_frame, 0)
    struct.pack_into("<f", header, 12, -1.0)
    struct.pack_into("<2H", header, 16, 3, 0)
    struct.pack_into("<f", header, 20, 100.0)
    params = bytearray(512)
    params[:4] = bytes([1, 0x50, 1, 84])
    pos = 4

    def record(gid: int, name: bytes, body: bytes) -> None:
        nonlocal pos
        rec = struct.pack("bb", len(name), gid) + name + struct.pack("<h", len(body) + 2) + body
        params[pos : pos + len(rec)] = rec
        pos += len(rec)

    record(-1, b"POINT", b"\x00")
    record(1, b"USED", struct.pack("<bB", 2, 0) + struct.pack("<H", points) + b"\x00")
    if frames_param is not None:
        record(1, b"FRAMES", struct.pack("<bB", 4, 0) + struct.pack("<f", frames_param) + b"\x00")
    return bytes(header + params)


@pytest.mark.parametrize(
    "points, last_frame, frames_param",
    [(1, 1, 1e9), (65535, 65535, None), (10, 65535, None)],
    ids=["billion_frames_param", "max_header", "65535_frames"],
)
def test_absurd_declared_sizes_are_refused_before_any_allocation(
    tmp_path: Path, points: int, last_frame: int, frames_param: float | None
) -> None:
    path = tmp_path / "liar.c3d"
    path.write_bytes(_tiny_c3d(points, last_frame, frames_param))
    assert path.stat().st_size == 1024
    tracemalloc.start()
    start = time.perf_counter()
    try:
        with pytest.raises(CaptureFormatError, match="declares"):
            read_capture(path)
        elapsed = time.perf_counter() - start
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert elapsed < 0.1, "refused before a parser process starts"
    assert peak < 1 << 20


def test_random_bytes_fail_cleanly(tmp_path: Path) -> None:
    rng = random.Random(1234)
    for k, size in enumerate([600, 1024, 5000, 40000]):
        path = tmp_path / f"garbage_{k}.c3d"
        path.write_bytes(rng.randbytes(size))
        with pytest.raises(CaptureFormatError):
            read_capture(path)
    # Garbage behind a plausible header and section start reaches the parsers, which must not hurt us.
    for k in range(3):
        body = bytearray(rng.randbytes(4 * 512))
        body[0:2] = bytes([2, 0x50])
        struct.pack_into("<5H", body, 2, 1, 0, 1, 2, 0)
        struct.pack_into("<fHHf", body, 12, -1.0, 4, 0, 100.0)
        body[512:516] = bytes([1, 0x50, 2, 84])
        path = tmp_path / f"plausible_{k}.c3d"
        path.write_bytes(bytes(body))
        try:
            read_capture(path, IngestConfig(c3d_timeout_s=30))
        except CaptureFormatError:
            pass


# -- limits and infrastructure ----------------------------------------------------------------------
def test_timeout_is_a_clean_error() -> None:
    with pytest.raises(CaptureFormatError, match="within 0.01 s"):
        read_capture(SAMPLE, IngestConfig(c3d_timeout_s=0.01))


@pytest.mark.shared
def test_a_hanging_parser_is_killed_and_the_fallback_runs(tmp_path: Path) -> None:
    """ANALOG:SCALE claiming 72 dimensions sends ezc3d 1.7.2 into a loop; py-c3d reads the file."""
    data = bytearray(shared_file("c3d/format_variants/sample01_Eb015vi.c3d").read_bytes())
    at = data.index(b"\x05\x02SCALE") + 2 + len(b"SCALE") + 2 + 1  # group 2 (ANALOG) SCALE's ndims
    assert data[at] == 1
    data[at] = 72
    path = tmp_path / "hang.c3d"
    path.write_bytes(bytes(data))
    start = time.perf_counter()
    cap = read_capture(path, IngestConfig(c3d_timeout_s=2.0))
    assert time.perf_counter() - start < 10.0
    assert (cap.n_frames, cap.n_points) == (450, 26)
    if cap.source.reader.startswith("py-c3d"):
        assert any("did not finish within 2 s" in w for w in cap.warnings)


def test_a_memory_limit_below_the_worker_itself_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="max_memory_mb"):
        read_capture(SAMPLE, IngestConfig(max_memory_mb=16))


def test_worker_that_cannot_start_is_an_internal_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(sys, "executable", str(tmp_path / "no-such-python"))
    with pytest.raises(RuntimeError) as info:
        read_capture(SAMPLE)
    assert not isinstance(info.value, CaptureFormatError)


def test_worker_import_failure_is_an_internal_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    fake = tmp_path / "python"
    fake.write_text("#!/bin/sh\necho 'ModuleNotFoundError: No module named ezc3d' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setattr(sys, "executable", str(fake))
    with pytest.raises(RuntimeError, match="ezc3d") as info:
        read_capture(SAMPLE)
    assert not isinstance(info.value, CaptureFormatError)
