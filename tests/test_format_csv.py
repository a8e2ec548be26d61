"""CSV reader: Vicon, Kinetics Toolkit and generic layouts on real files, against C3D and TRC, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from dsmc_testutil import SAMPLES, ids, shared_file, shared_files

from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError
from pipeline.formats import read_capture

#: What MANIFEST.md says each readable file holds: (frames, points, rate Hz, layout).
MANIFEST = {
    "pyomeca_markers.csv": (580, 51, 100.0, "vicon"),
    "ktk_kinematics_tennis_serve.csv": (1092, 39, 50.0, "kinetics_toolkit"),
    "bvhtoolbox_walk01_pos.csv": (101, 24, 24.0, "generic"),
}
#: Files that hold no positions: the words the error must contain.
REJECTED = {
    "bvhtoolbox_walk01_rot.csv": "not consecutive x, y, z",
    "bvhtoolbox_walk01_hierarchy.csv": "no time column",
    "pyomeca_markers_without_header.csv": "no header line",
}

VICON_CSV = SAMPLES / "pyomeca_markers.csv"
KTK_CSV = SAMPLES / "ktk_kinematics_tennis_serve.csv"
KTK_C3D = SAMPLES / "ktk_kinematics_tennis_serve.c3d"
PYOMECA_TRC = SAMPLES / "pyomeca_markers.trc"
SHARED_CSV = shared_files("csv/*.csv")


def write_generic(path: Path, header: list[str], rows: list[list[float]]) -> Path:
    body = "\n".join(",".join("" if not np.isfinite(v) else repr(float(v)) for v in r) for r in rows)
    path.write_text(",".join(header) + "\n" + body + "\n")
    return path


def body_csv(path: Path, scale: float = 1.0, t_n: int = 4, header_unit: str = "") -> Path:
    """Generic CSV of 8 points of a 1.75 m standing body, Z up, in metres times ``scale``."""
    names = ["Head", "LShoulder", "RShoulder", "LASIS", "RASIS", "LAnkle", "RAnkle", "LToe"]
    base = np.array(
        [[0, 0, 1.75], [0, 0.18, 1.45], [0, -0.18, 1.45], [0.05, 0.12, 1.0], [0.05, -0.12, 1.0],
         [0, 0.1, 0.08], [0, -0.1, 0.08], [0.15, 0.1, 0.02]]
    )
    header = ["time"] + [f"{n}_{a}{header_unit}" for n in names for a in "xyz"]
    rows = [[f / 100.0] + list((base * scale + [0.01 * f, 0, 0]).ravel()) for f in range(t_n)]
    return write_generic(path, header, rows)


def test_module_uses_the_standard_library_csv() -> None:
    import pipeline.formats.delimited as reader

    assert reader._stdcsv.__name__ == "csv" and hasattr(reader._stdcsv, "reader")


# -- real files -----------------------------------------------------------------------------------


@pytest.mark.shared
@pytest.mark.parametrize("path", SHARED_CSV, ids=ids(SHARED_CSV))
def test_shared_csv_matches_manifest(path: Path, cfg: IngestConfig) -> None:
    if path.name in REJECTED:
        with pytest.raises(CaptureFormatError) as exc:
            read_capture(path, cfg)
        msg = str(exc.value)
        assert "\n" not in msg and REJECTED[path.name] in msg and "expected" in msg
        return
    cap = read_capture(path, cfg)
    assert cap.source.format == "csv" and cap.time[0] == 0.0
    json.dumps(cap.source.to_json())  # extra must be JSON-serialisable
    if path.name in MANIFEST:
        frames, points, rate, layout = MANIFEST[path.name]
        assert (cap.n_frames, cap.n_points) == (frames, points)
        assert cap.rate_hz == pytest.approx(rate, rel=2e-4)  # bvh-toolbox's column gives 23.998-24.000
        assert cap.source.extra["layout"] == layout


@pytest.mark.shared
def test_bvhtoolbox_positions_are_y_up_cm() -> None:
    """A BVH conversion: Y up and cm, both told from the body (head/neck above feet; 1.9 m tall)."""
    cap = read_capture(shared_file("csv/bvhtoolbox_walk01_pos.csv"))
    assert cap.source.up_axis == "y" and cap.source.extra["up_axis_rule"].startswith("landmarks")
    assert cap.source.units == "cm (inferred)"
    assert cap.rate_hz == pytest.approx(24.0, abs=1e-3)
    dz = np.median(cap.point("Head")[:, 2] - cap.point("LeftFoot")[:, 2])
    assert 1.2 < dz < 1.9
    np.testing.assert_allclose(cap.point("Hips")[0], [0.0, 0.0, 1.03511], atol=1e-9)  # file: 0, 103.511, 0


def test_vicon_sample() -> None:
    cap = read_capture(VICON_CSV)
    assert (cap.n_frames, cap.n_points, cap.rate_hz) == (580, 51, 100.0)
    assert cap.source.units == "mm" and cap.source.up_axis == "z"
    assert cap.source.extra["layout"] == "vicon" and cap.source.extra["subjects"] == ["Daphnee", "boite"]
    assert {"Daphnee:WRIST", "Daphnee:INDEX", "boite:gauche_ext"} <= set(cap.point_names)
    # 915 empty cells in the file, in whole samples (x, y and z together): 305 gaps.
    assert int((~cap.valid).sum()) == 305
    assert not any("up axis" in w for w in cap.warnings)
    d = np.nanmedian(cap.point("Daphnee:STER") - cap.point("Daphnee:ASISl"), axis=0)
    assert 0.3 < d[2] < 0.5 and d[2] > 2 * np.hypot(d[0], d[1])
    np.testing.assert_allclose(cap.point("boite:gauche_ext")[0], [0.0441628, -0.276862, 0.675697], atol=1e-12)
    np.testing.assert_allclose(cap.time, np.arange(580) / 100.0)


def test_ktk_csv_equals_its_c3d() -> None:
    """The KTK CSV and the C3D of the same serve, read with ezc3d directly: same canonical numbers."""
    ezc3d = pytest.importorskip("ezc3d")
    c3d = ezc3d.c3d(str(KTK_C3D))
    params = c3d["parameters"]["POINT"]
    assert params["UNITS"]["value"][0].strip() == "m"
    scale = {"m": 1.0, "mm": 1e-3}[params["UNITS"]["value"][0].strip()]
    ref = c3d["data"]["points"][:3].transpose(2, 1, 0) * scale  # (T, P, 3), Z up as C3D stores it
    labels = [str(s).split(":", 1)[-1] for s in params["LABELS"]["value"]]
    cap = read_capture(KTK_CSV)
    assert list(cap.point_names) == labels
    assert cap.rate_hz == float(params["RATE"]["value"][0]) == 50.0
    assert cap.n_frames == ref.shape[0]
    assert cap.source.up_axis == "z" and cap.source.scale_to_m == 1.0
    np.testing.assert_allclose(cap.points, ref, rtol=0, atol=1e-6)  # float32 in the C3D
    assert np.abs(cap.points - ref).max() < 1e-7
    np.testing.assert_allclose(cap.time, np.arange(ref.shape[0]) / 50.0)
    assert cap.valid.all()
    # Upright: C7 about 1.4 m above the ankle.
    assert 1.2 < np.median(cap.point("C7")[:, 2] - cap.point("LANK")[:, 2]) < 1.6


def test_pyomeca_trc_and_csv_are_two_takes_of_one_subject() -> None:
    """Same study, subject and lab frame, but *not* the same frames: the TRC (93 frames) matches no
    CSV frame (the nearest is 32 mm away on average over 43 shared markers); rigid distances agree."""
    trc = read_capture(PYOMECA_TRC)
    csv = read_capture(VICON_CSV)
    short = {n.split(":", 1)[-1]: i for i, n in enumerate(csv.point_names) if n.startswith("Daphnee:")}
    shared = [n for n in trc.point_names if n in short]
    assert len(shared) == 43 and trc.source.up_axis == csv.source.up_axis == "z"
    a = trc.points[:, [trc.index(n) for n in shared]]
    b = csv.points[:, [short[n] for n in shared]]
    dist = np.nanmean(np.linalg.norm(a[:, None] - b[None], axis=3), axis=2)  # (93, 580)
    assert np.nanmin(dist) > 0.02
    for p, q in [("ASISl", "ASISr"), ("PSISl", "PSISr"), ("EPICl", "EPICm"), ("STYLr", "STYLu")]:
        da = np.nanmedian(np.linalg.norm(trc.point(p) - trc.point(q), axis=1))
        db = np.nanmedian(np.linalg.norm(csv.points[:, short[p]] - csv.points[:, short[q]], axis=1))
        assert abs(da - db) < 0.005, (p, q, da, db)
    pelvis = ["ASISl", "ASISr", "PSISl", "PSISr"]
    ca = np.nanmean(trc.points[:, [trc.index(n) for n in pelvis]], axis=(0, 1))
    cb = np.nanmean(csv.points[:, [short[n] for n in pelvis]], axis=(0, 1))
    assert np.linalg.norm(ca - cb) < 0.1


# -- Vicon layout details -------------------------------------------------------------------------


def vicon_text(sections_before: str = "", sections_after: str = "", nl: str = "\r\n") -> str:
    lines = [
        "Trajectories,,,,,,,,",
        "200,,,,,,,,",
        ",,S:Head,,,S:LAnkle,,,",
        "Frame,Sub Frame,X,Y,Z,X,Y,Z",
        ",,mm,mm,mm,mm,mm,mm",
        "10,0,0,0,1700,0,100,80",
        "11,0,1,0,1700,,,",
        "12,0,2,0,1700,0,100,80",
    ]
    return sections_before + nl.join(lines) + nl + sections_after


DEVICES = "Devices\r\n1000\r\n,,Force Plate,,\r\nFrame,Sub Frame,Fx,Fy,Fz\r\n,,N,N,N\r\n1,0,1,2,3\r\n\r\n"
MODEL = "\r\nModel Outputs\r\n200\r\n,,S:LHipAngles,,\r\nFrame,Sub Frame,X,Y,Z\r\n,,deg,deg,deg\r\n10,0,5,5,5\r\n"


@pytest.mark.parametrize("before,after", [("", ""), (DEVICES, ""), ("", MODEL), (DEVICES, MODEL)])
def test_vicon_reads_only_trajectories(tmp_path: Path, before: str, after: str) -> None:
    p = tmp_path / "v.csv"
    p.write_text(vicon_text(before, after), newline="")
    cap = read_capture(p)
    assert cap.point_names == ("S:Head", "S:LAnkle") and cap.n_frames == 3 and cap.rate_hz == 200.0
    np.testing.assert_allclose(cap.time, [0, 0.005, 0.01])
    assert cap.source.extra["first_frame"] == 10
    np.testing.assert_allclose(cap.points[0, 0], [0, 0, 1.7])
    assert not cap.valid[1, 1] and cap.valid.sum() == 5


def test_vicon_without_trajectories_fails(tmp_path: Path) -> None:
    p = tmp_path / "d.csv"
    p.write_text(DEVICES)
    with pytest.raises(CaptureFormatError, match="Trajectories"):
        read_capture(p)


# -- generic layout details -----------------------------------------------------------------------


def test_generic_units_inferred_from_body(tmp_path: Path) -> None:
    cap = read_capture(body_csv(tmp_path / "mm.csv", scale=1000.0))
    assert cap.source.units == "mm (inferred)" and cap.source.up_axis == "z"
    assert cap.rate_hz == pytest.approx(100.0)
    assert np.median(cap.point("Head")[:, 2] - cap.point("LAnkle")[:, 2]) == pytest.approx(1.67)


def test_generic_unit_hint_in_header(tmp_path: Path) -> None:
    cap = read_capture(body_csv(tmp_path / "cm.csv", scale=100.0, header_unit=" (cm)"))
    assert cap.source.units == "cm" and cap.source.scale_to_m == 0.01


def test_generic_few_points_assume_metres(tmp_path: Path) -> None:
    p = write_generic(tmp_path / "few.csv", ["Time", "a.X", "a.Y", "a.Z"], [[0, 1, 2, 3], [0.5, 1, 2, np.nan]])
    cap = read_capture(p)
    assert cap.source.units == "m (assumed)" and any("assumed m" in w for w in cap.warnings)
    assert cap.rate_hz == 2.0 and cap.valid.tolist() == [[True], [False]]
    np.testing.assert_allclose(cap.points[0, 0], [1, 2, 3])


def test_generic_skips_quaternions_and_odd_columns(tmp_path: Path) -> None:
    header = ["t", "frame", "p_x", "p_y", "p_z", "q.x", "q.y", "q.z", "q.w", "label"]
    p = tmp_path / "q.csv"
    p.write_text(",".join(header) + "\n0,1,1,2,3,0,0,0,1,walk\n0.1,2,1,2,3,0,0,0,1,walk\n")
    cap = read_capture(p)
    assert cap.point_names == ("p",)
    assert any("outside x, y, z triplets" in w for w in cap.warnings)


@pytest.mark.parametrize("sep", ["\t", ";"])
def test_generic_other_delimiters(tmp_path: Path, sep: str) -> None:
    p = tmp_path / "s.csv"
    p.write_text(sep.join(["time", "a_x", "a_y", "a_z"]) + "\n" + "\n".join(f"{i / 10}{sep}1{sep}2{sep}3" for i in range(3)) + "\n")
    cap = read_capture(p)
    assert cap.n_frames == 3 and cap.rate_hz == pytest.approx(10.0)


def test_generic_needs_time_or_config_rate(tmp_path: Path) -> None:
    p = write_generic(tmp_path / "nt.csv", ["a_x", "a_y", "a_z"], [[1, 2, 3], [1, 2, 3]])
    with pytest.raises(CaptureFormatError, match="no time column"):
        read_capture(p)
    cap = read_capture(p, IngestConfig(rate_hz=30.0))
    assert cap.rate_hz == 30.0 and cap.n_frames == 2


def test_generic_detects_y_up_body(tmp_path: Path) -> None:
    src = body_csv(tmp_path / "z.csv", scale=1.0)
    z_up = read_capture(src)
    # The same body written Y up: (x, y, z)_Zup -> (x, z, -y)_Yup.
    lines = src.read_text().splitlines()
    rows = [[float(c) for c in ln.split(",")] for ln in lines[1:]]
    out = []
    for r in rows:
        xyz = np.array(r[1:]).reshape(-1, 3)
        out.append([r[0]] + list(np.column_stack([xyz[:, 0], xyz[:, 2], -xyz[:, 1]]).ravel()))
    y_file = write_generic(tmp_path / "y.csv", lines[0].split(","), out)
    cap = read_capture(y_file)
    assert cap.source.up_axis == "y" and any("up axis +y" in w for w in cap.warnings)
    np.testing.assert_allclose(cap.points, z_up.points, atol=1e-12)
    forced = read_capture(y_file, IngestConfig(up_axis="z"))
    assert forced.source.up_axis == "z" and forced.source.extra["up_axis_rule"] == "config"


# -- overrides on the real samples ----------------------------------------------------------------


def test_overrides_units_up_rate() -> None:
    base = read_capture(KTK_CSV)
    cap = read_capture(KTK_CSV, IngestConfig(units="mm", up_axis="y", rate_hz=25.0))
    assert cap.source.units == "mm (config)" and cap.source.up_axis == "y"
    assert cap.rate_hz == 25.0 and cap.time[1] == pytest.approx(0.04)
    b, c = base.point("C7")[0], cap.point("C7")[0]
    np.testing.assert_allclose(c, 1e-3 * np.array([b[0], -b[2], b[1]]), rtol=1e-12)
    vic = read_capture(VICON_CSV, IngestConfig(rate_hz=50.0, units="cm"))
    assert vic.rate_hz == 50.0 and vic.time[2] == pytest.approx(0.04) and vic.source.scale_to_m == 0.01


# -- bad input ------------------------------------------------------------------------------------


@pytest.mark.parametrize("src", [VICON_CSV, KTK_CSV], ids=["vicon", "ktk"])
@pytest.mark.parametrize("frac", [0.0003, 0.002, 0.01, 0.2, 0.6, 0.9995])
def test_truncated_copies_parse_or_fail_cleanly(tmp_path: Path, src: Path, frac: float) -> None:
    blob = src.read_bytes()
    cut = tmp_path / "cut.csv"
    cut.write_bytes(blob[: max(1, int(len(blob) * frac))])
    try:
        cap = read_capture(cut)
    except CaptureFormatError as exc:
        assert "\n" not in str(exc)
        return
    full = read_capture(src)
    assert 1 <= cap.n_frames <= full.n_frames and cap.point_names == full.point_names
    k = cap.n_frames - 1
    np.testing.assert_array_equal(cap.points[:k], full.points[:k])


def test_header_wider_than_the_data_is_refused(tmp_path: Path) -> None:
    n = 20_000
    p = tmp_path / "wide.csv"
    p.write_text("time," + ",".join(f"m{i}_x,m{i}_y,m{i}_z" for i in range(n)) + "\n" + "".join(f"{i / 10}\n" for i in range(n)))
    with pytest.raises(CaptureFormatError, match="do not fit"):
        read_capture(p)


@pytest.mark.parametrize(
    "blob",
    [
        bytes(range(256)) * 4,
        b"\xff\xfe\xfa junk \x80\x81\n,,,\n",
        b"time,a_x,a_y,a_z\n0,1,2,oops\n",
        b"time,a_x,a_y,a_z\n0,1,2,3\n0,1,2,3\n",
        b"Trajectories\n100\n",
        b"Trajectories\nfast\n,,A,,\nFrame,Sub Frame,X,Y,Z\n,,mm,mm,mm\n1,0,1,2,3\n",
        b"Trajectories\n100\n,,A,,\nFrame,Sub Frame,X,Y,Z\n,,mm,m,mm\n1,0,1,2,3\n",
        b"Time,C7[0],C7[1],C7[2],C7[3]\n0,1,2,3,1\n0,1,2,3,1\n",
        b'time,"a_x,a_y\n0,1,2\n',
        b"\n\n\n",
        b"time,speed,heading\n0,1,2\n0.1,1,2\n",
    ],
    ids=[
        "binary", "latin1-junk", "non-numeric", "time-repeats", "vicon-cut", "vicon-no-rate",
        "vicon-mixed-units", "ktk-time-repeats", "open-quote", "blank", "no-positions",
    ],
)
def test_garbage_fails_cleanly(tmp_path: Path, blob: bytes) -> None:
    p = tmp_path / "bad.csv"
    p.write_bytes(blob)
    with pytest.raises(CaptureFormatError) as exc:
        read_capture(p)
    assert "\n" not in str(exc.value)
