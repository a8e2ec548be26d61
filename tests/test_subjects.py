"""Several subjects in one file: one capture per performer, ``<stem>@<subject>``, each with the numbers of a
file holding that subject alone, in C3D, TRC, CSV and MCAP alike; subjects that cannot be told apart fail alone.

The files are made here from the bundled tennis serve (its first 2 s): the second subject is a renamed copy
shifted 1.5 m along x, and the one-subject files are cut from the same arrays by the same writers.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from dsmc_testutil import SAMPLES, dsmc, shared_file

from pipeline import landmarks
from pipeline.batch import up_to_date
from pipeline.canonical import Capture
from pipeline.config import Config, LandmarksConfig, load_config
from pipeline.errors import SubjectError
from pipeline.formats import read_capture
from pipeline.ingest import ingest_one

FRAMES = 100  # 2 s at 50 Hz
RATE = 50.0
SUBJECTS = {"Derrick": 0.0, "Viktor": 1.5}  # subject -> x shift, m
FORMATS = ("c3d", "trc", "csv", "mcap")
RUN = ["--set", "video.enabled=false", "--set", "export.enabled=true", "--set", "run.max_duration_s=1",
       "--set", "run.methods=[jacobian]", "--no-progress", "--jobs", "2"]


def _serve() -> tuple[list[str], np.ndarray]:
    """The tennis serve's marker names without their ``Derrick:`` prefix and its first frames, ``(T, P, 3)``
    float64 m, Z up (the C3D's own axes and unit), as ezc3d reads them."""
    import ezc3d

    c = ezc3d.c3d(str(SAMPLES / "ktk_kinematics_tennis_serve.c3d"))
    assert c["parameters"]["POINT"]["UNITS"]["value"][0].strip() == "m"
    names = [str(s).split(":", 1)[-1] for s in c["parameters"]["POINT"]["LABELS"]["value"]]
    return names, np.asarray(c["data"]["points"][:3, :, :FRAMES].transpose(2, 1, 0), dtype=np.float64)


def _bodies(subjects: list[tuple[str, float]], label) -> tuple[list[str], np.ndarray]:
    """Every subject's markers side by side: names ``label(subject, marker)`` and points ``(T, P, 3)`` float64
    m, Z up, each subject's shifted along x by its own amount (m)."""
    names, pts = _serve()
    out_names, blocks = [], []
    for subject, dx in subjects:
        out_names += [label(subject, n) for n in names]
        blocks.append(pts + np.array([dx, 0.0, 0.0]))
    return out_names, np.concatenate(blocks, axis=1)


def _vicon(subject: str, marker: str) -> str:
    return f"{subject}:{marker}" if subject else marker


def write_c3d(path: Path, subjects: list[tuple[str, float]]) -> Path:
    import ezc3d

    names, pts = _bodies(subjects, _vicon)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [RATE]
    c["parameters"]["POINT"]["UNITS"]["value"] = ["m"]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(names)
    raw = np.ones((4, len(names), FRAMES))
    raw[:3] = pts.transpose(2, 1, 0)
    c["data"]["points"] = raw
    c.write(str(path))
    return path


def write_trc(path: Path, subjects: list[tuple[str, float]]) -> Path:
    names, pts = _bodies(subjects, _vicon)
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{RATE:g}\t{RATE:g}\t{FRAMES}\t{len(names)}\tmm\t{RATE:g}\t1\t{FRAMES}",
        "Frame#\tTime\t" + "\t".join(f"{n}\t\t" for n in names),
        "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(len(names))),
        "",
    ]
    for i in range(FRAMES):
        lines.append(f"{i + 1}\t{i / RATE:.3f}\t" + "\t".join(f"{v:.6f}" for v in (1000.0 * pts[i]).ravel()))
    path.write_text("\n".join(lines) + "\n")
    return path


def write_csv(path: Path, subjects: list[tuple[str, float]]) -> Path:
    """Vicon Nexus's trajectory export: section name, rate, ``Subject:Marker`` labels, axes, units, rows."""
    names, pts = _bodies(subjects, _vicon)
    lines = [
        "Trajectories",
        f"{RATE:g}",
        ",," + ",".join(f"{n},," for n in names),
        "Frame,Sub Frame," + ",".join("X,Y,Z" for _ in names),
        ",," + ",".join("mm,mm,mm" for _ in names),
    ]
    for i in range(FRAMES):
        lines.append(f"{i + 1},0," + ",".join(f"{v:.6f}" for v in (1000.0 * pts[i]).ravel()))
    path.write_text("\n".join(lines) + "\n")
    return path


_TF = "\n" + "=" * 80 + "\n"
TF_MSGDEF = _TF.join([
    "geometry_msgs/TransformStamped[] transforms",
    "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\nTransform transform",
    "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id",
    "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec",
    "MSG: geometry_msgs/Transform\nVector3 translation\nQuaternion rotation",
    "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z",
    "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
])


def write_mcap(path: Path, subjects: list[tuple[str, float]]) -> Path:
    """ROS 2 ``/tf`` as the Vicon bridge publishes it: a frame ``vicon/<subject>/<marker>`` per marker."""
    from mcap_ros2.writer import Writer

    names, pts = _bodies(subjects, lambda s, m: f"vicon/{s}/{m}")
    with open(path, "wb") as fh:
        w = Writer(fh)
        schema = w.register_msgdef("tf2_msgs/msg/TFMessage", TF_MSGDEF)
        for i in range(FRAMES):
            ns = 1_700_000_000 * 10**9 + i * 20_000_000
            stamp = {"sec": ns // 10**9, "nanosec": ns % 10**9}
            tfs = [{"header": {"stamp": stamp, "frame_id": "world"}, "child_frame_id": n,
                    "transform": {"translation": dict(zip("xyz", map(float, pts[i, j]), strict=True)),
                                  "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}
                   for j, n in enumerate(names)]
            w.write_message("/tf", schema, {"transforms": tfs}, log_time=ns, publish_time=ns)
        w.finish()
    return path


WRITERS = {"c3d": write_c3d, "trc": write_trc, "csv": write_csv, "mcap": write_mcap}


#: The one-subject files the batch runs beside the two-subject files (a capture costs seconds, most of
#: them its plots). Every format's and subject's cut is compared with its one-subject file at ingest, bit
#: for bit, and the pipeline after ingest is a function of the capture alone.
RUN_ALONE = {"c3d": "Derrick", "mcap": "Viktor"}


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> Path:
    """Per format ``<fmt>_two`` (Derrick and Viktor), ``<fmt>_derrick`` and ``<fmt>_viktor``; and
    ``mixed.c3d``, whose second body has no prefix (its subjects cannot be told apart)."""
    d = tmp_path_factory.mktemp("subjects")
    for fmt, write in WRITERS.items():
        write(d / f"{fmt}_two.{fmt}", list(SUBJECTS.items()))
        for s, dx in SUBJECTS.items():
            write(d / f"{fmt}_{s.lower()}.{fmt}", [(s, dx)])
    write_c3d(d / "mixed.c3d", [("Derrick", 0.0), ("", 1.5)])
    return d


@pytest.fixture(scope="module")
def batch(files, tmp_path_factory) -> Path:
    """What the batch runs: every two-subject file, one one-subject file per format, and ``mixed.c3d``."""
    d = tmp_path_factory.mktemp("batch")
    names = [f"{fmt}_two.{fmt}" for fmt in FORMATS] + [f"{f}_{s.lower()}.{f}" for f, s in RUN_ALONE.items()]
    for name in names + ["mixed.c3d"]:
        (d / name).symlink_to(files / name)
    return d


def _same_points(a: Capture, b: Capture) -> None:
    """Bit for bit the same capture contents: names, points, gaps, clock and rate."""
    assert a.point_names == b.point_names
    assert np.array_equal(a.points, b.points, equal_nan=True) and np.array_equal(a.valid, b.valid)
    assert np.array_equal(a.time, b.time) and a.rate_hz == b.rate_hz
    assert (a.source.units, a.source.up_axis, a.source.scale_to_m) == (b.source.units, b.source.up_axis,
                                                                         b.source.scale_to_m)


# -- naming and reading -----------------------------------------------------------------------------


@pytest.mark.parametrize("name, subject", [
    ("Derrick:RSHO", "Derrick"), ("RSHO", ""), ("/mocap/Derrick:RSHO/pose", "Derrick"),
    ("vicon/Viktor/RSHO", "Viktor"), ("/vicon/Viktor/RSHO", "Viktor"), ("/mocap/RSHO/pose", "mocap"),
    ("/RSHO/pose", ""), ("a:b:RSHO", "a:b"),
])
def test_a_point_names_its_subject(name, subject):
    assert landmarks.subject_of(name) == subject


@pytest.mark.parametrize("fmt", FORMATS)
def test_each_format_gives_each_subject_the_points_of_a_file_holding_it_alone(files, fmt):
    two = read_capture(files / f"{fmt}_two.{fmt}")
    found = landmarks.subjects(two, LandmarksConfig())
    assert found.names == found.performers == ("Derrick", "Viktor") and found.several
    for s in SUBJECTS:
        cut = landmarks.pick(two, found, s)
        alone = read_capture(files / f"{fmt}_{s.lower()}.{fmt}")
        _same_points(cut, alone)
        assert cut.name == f"{fmt}_two@{s}" and cut.source.subject == s and alone.source.subject is None
        assert all(landmarks.subject_of(n) == s for n in cut.point_names)
    with pytest.raises(SubjectError, match=r"holds 2 subjects \(Derrick, Viktor\)"):
        landmarks.pick(two, found, None)


def test_a_performer_beside_a_prop_stays_one_capture_as_before():
    """The bundled Vicon CSV holds Daphnee and a box (``boite``): one performer, so one capture, the file's own."""
    path = SAMPLES / "pyomeca_markers.csv"
    cap = read_capture(path)
    found = landmarks.subjects(cap, LandmarksConfig())
    assert found.names == ("boite", "Daphnee") and found.performers == ("Daphnee",) and not found.several
    assert landmarks.pick(cap, found, None) is cap
    got, lm = ingest_one(path, Config())
    assert got.equals(cap) and got.name == "pyomeca_markers" and lm.preset == "irsst_upper_limb"
    # Asked for by name, the performer keeps the box beside it: the same points, the subject recorded.
    daphnee = landmarks.pick(cap, found, "Daphnee")
    _same_points(daphnee, cap)
    assert daphnee.name == cap.name and daphnee.source.subject == "Daphnee"


@pytest.mark.shared
@pytest.mark.parametrize("rel, performer", [
    ("c3d/gait/ktk_kinematics_basket_sprint.c3d", "BodyL"),  # rigid-body clusters beside the body
    ("c3d/arm_hand/ART-Human_tools_integer_6dofLimbs.c3d", "Human3"),  # a body and its tools
])
def test_real_files_with_props_are_one_capture(rel, performer):
    cap = read_capture(shared_file(rel))
    found = landmarks.subjects(cap, LandmarksConfig())
    assert found.performers == (performer,) and len(found.names) > 1
    assert landmarks.pick(cap, found, None) is cap


@pytest.mark.shared
def test_a_skeleton_is_one_body_whatever_its_prefixes():
    cap = read_capture(shared_file("bvh/misc/bvhpython_test_freebvh.bvh"))  # mixamorig:Hips ...
    found = landmarks.subjects(cap, LandmarksConfig())
    assert found.names == found.performers == () and landmarks.pick(cap, found, None) is cap


# -- the batch --------------------------------------------------------------------------------------


def _metrics(folder: Path) -> dict:
    """A capture's metrics as stored, without what names it or depends on the machine (wall times)."""
    def strip(v):
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items() if k not in ("seconds", "plan_seconds", "real_time_factor")}
        if isinstance(v, list):
            return [strip(x) for x in v]
        return v

    m = json.loads((folder / "metrics.json").read_text())
    # The reader's warnings are the file's: in a two-subject file they may name the other subject's points.
    m["warnings"] = [w.replace("Derrick:", "<subject>:").replace("Viktor:", "<subject>:") for w in m["warnings"]]
    return strip({k: v for k, v in m.items() if k not in ("capture", "file", "subject", "timings", "provenance",
                                                          "sha256", "seconds")})


def _arrays(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "track.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files if k != "meta"}


@pytest.fixture(scope="module")
def run(batch, tmp_path_factory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("run") / "out"
    proc = dsmc("run", str(batch), "--out", str(out), *RUN)
    return out, proc


def test_a_two_subject_file_gives_two_captures_with_the_numbers_of_each_alone(run):
    out, proc = run
    assert proc.returncode == 3, proc.stderr  # mixed.c3d alone fails
    for fmt in FORMATS:
        for s in SUBJECTS:
            cut = out / f"{fmt}_two@{s}"
            m = json.loads((cut / "metrics.json").read_text())
            assert m["status"] == "ok" and m["capture"] == f"{fmt}_two@{s}", (fmt, s)
            assert m["subject"] == s and m["provenance"]["subject"] == s
            assert json.loads((cut / "export" / "jacobian.json").read_text())["subject"] == s
        if fmt not in RUN_ALONE:
            continue
        s = RUN_ALONE[fmt]
        cut, alone = out / f"{fmt}_two@{s}", out / f"{fmt}_{s.lower()}"
        assert _metrics(cut) == _metrics(alone), (fmt, s)
        ta, tb = _arrays(cut), _arrays(alone)
        assert ta.keys() == tb.keys() and all(np.array_equal(ta[k], tb[k], equal_nan=ta[k].dtype.kind == "f")
                                              for k in ta), (fmt, s)
        for f in ("jacobian.bvh", "jacobian_angles.csv"):
            assert (cut / "export" / f).read_bytes() == (alone / "export" / f).read_bytes(), (fmt, s, f)
        m = json.loads((alone / "metrics.json").read_text())
        assert "subject" not in m and "subject" not in m["provenance"]  # a one-subject file: as before
    rows = {r["capture"]: r for r in csv.DictReader((out / "summary.csv").open())}
    assert {f"{fmt}_two@{s}" for fmt in FORMATS for s in SUBJECTS} <= set(rows)
    assert not any(k == "subject" for k in next(iter(rows.values())))  # run's summary names the capture
    manifest = {c["capture"]: c for c in json.loads((out / "run.json").read_text())["captures"]}
    assert manifest["c3d_two@Viktor"]["subject"] == "Viktor" and "subject" not in manifest["c3d_derrick"]
    report = (out / "report.html").read_text()
    assert "c3d_two@Derrick" in report and "mcap_two@Viktor" in report


def test_subjects_that_cannot_be_told_apart_fail_alone_in_one_line(run):
    out, proc = run
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in proc.stderr
    assert errors[0].startswith("error: mixed.c3d: cannot tell its subjects apart: points without a subject prefix")
    m = json.loads((out / "mixed" / "metrics.json").read_text())
    assert m["status"] == "failed" and m["capture"] == "mixed"
    assert sum(json.loads(p.read_text())["status"] == "ok" for p in out.glob("*/metrics.json")) == 2 * len(FORMATS) + len(RUN_ALONE)


def test_a_rerun_tells_the_subjects_apart(run, batch):
    out, _ = run
    cfg = load_config(out / ".dsmc" / "config.json")
    two = batch / "c3d_two.c3d"
    assert up_to_date(out / "c3d_two@Derrick", two, cfg, "Derrick") is not None
    assert up_to_date(out / "c3d_two@Derrick", two, cfg, "Viktor") is None  # made for the other subject
    assert up_to_date(out / "c3d_two@Derrick", two, cfg) is None  # nor is it the file's own capture
    proc = dsmc("run", str(batch), "--out", str(out), *RUN)
    assert proc.returncode == 3, proc.stderr
    assert f"{2 * len(FORMATS) + len(RUN_ALONE)} up to date and skipped" in proc.stdout


def test_landmarks_subject_keeps_one(run, files, tmp_path):
    out, _ = run
    proc = dsmc("run", str(files / "trc_two.trc"), "--out", str(tmp_path), "--set", "landmarks.subject=Viktor", *RUN)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.parent.name for p in tmp_path.glob("*/metrics.json")) == ["trc_two@Viktor"]
    assert _metrics(tmp_path / "trc_two@Viktor") == _metrics(out / "trc_two@Viktor")
    m = json.loads((tmp_path / "trc_two@Viktor" / "metrics.json").read_text())
    assert m["subject"] == "Viktor" and m["provenance"]["subject"] == "Viktor"
    # A file that lacks it fails, naming the subjects it has (every input: exit 2).
    proc = dsmc("ingest", str(files / "csv_two.csv"), str(files / "c3d_derrick.c3d"), "--out", str(tmp_path / "i"),
                "--set", "landmarks.subject=Nobody", "--no-progress")
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert proc.returncode == 2 and len(errors) == 2 and "Traceback" not in proc.stderr
    assert "csv_two.csv: no subject 'Nobody' (landmarks.subject); its subjects are Derrick, Viktor" in errors[0]
    assert "c3d_derrick.c3d: no subject 'Nobody' (landmarks.subject); its subjects are Derrick" in errors[1]


# -- ingest and inspect -----------------------------------------------------------------------------


def test_ingest_writes_a_capture_per_subject(files, tmp_path):
    proc = dsmc("ingest", str(files / "mcap_two.mcap"), str(files / "trc_derrick.trc"), "--out", str(tmp_path),
                "--no-progress")
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader((tmp_path / "summary.csv").open()))
    assert [(Path(r["output"]).name, r["subject"]) for r in rows] == [
        ("mcap_two@Derrick.mcap.npz", "Derrick"), ("mcap_two@Viktor.mcap.npz", "Viktor"), ("trc_derrick.trc.npz", "")]
    for s in SUBJECTS:
        cap = Capture.load(tmp_path / f"mcap_two@{s}.mcap.npz")
        assert cap.name == f"mcap_two@{s}" and cap.source.subject == s
        _same_points(cap, read_capture(files / f"mcap_{s.lower()}.mcap"))
    assert Capture.load(tmp_path / "trc_derrick.trc.npz").source.subject is None


def test_one_subject_failing_does_not_stop_the_other(files, tmp_path):
    """A mapping that names Derrick's points: Derrick's capture is written, Viktor's fails alone (exit 3)."""
    proc = dsmc("ingest", str(files / "c3d_two.c3d"), "--out", str(tmp_path), "--no-progress",
                "--set", 'landmarks.mapping={right_hand: "Derrick:RFIN"}')
    assert proc.returncode == 3, proc.stderr
    rows = {r["subject"]: r for r in csv.DictReader((tmp_path / "summary.csv").open())}
    assert rows["Derrick"]["status"] == "ok" and rows["Viktor"]["status"] == "failed"
    assert "landmarks.mapping right_hand='Derrick:RFIN': no such point" in rows["Viktor"]["error"]
    assert (tmp_path / "c3d_two@Derrick.c3d.npz").is_file() and not (tmp_path / "c3d_two@Viktor.c3d.npz").exists()


def test_inspect_lists_the_subjects(files):
    proc = dsmc("inspect", str(files / "csv_two.csv"), "--json")
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert [(e["name"], e["points"], e["performer"], e["landmark_preset"]) for e in d["subjects"]] == [
        ("Derrick", 39, True, "plug_in_gait"), ("Viktor", 39, True, "plug_in_gait")]
    assert d["landmark_preset"] is None and d["subjects_problem"] is None
    text = dsmc("inspect", str(files / "mixed.c3d")).stdout
    assert "cannot tell its subjects apart" in text


@pytest.mark.parametrize("case", ["unprefixed copy", "doubled names", "two prefixes in one capture"])
def test_names_two_points_answer_are_never_taken_silently(tmp_path, case):
    """Today's silent pick of the first subject is gone: each is a one-line SubjectError naming the file."""
    if case == "unprefixed copy":  # Derrick's markers, and a stray RSHO beside Derrick:RSHO
        names, pts = _bodies([("Derrick", 0.0)], _vicon)
        cap = _capture(names + ["RSHO"], np.concatenate([pts, pts[:, [names.index("Derrick:RSHO")]]], axis=1))
        match = r"'RSHO', which could be Derrick:RSHO or RSHO"
    elif case == "doubled names":  # two bodies with no prefix: the reader renames the second copies X_2
        path = write_trc(tmp_path / "doubled.trc", [("", 0.0), ("", 1.5)])
        cap = read_capture(path)
        assert "RSHO_2" in cap.point_names
        match = r"the left arm's points \(LSHO, LELB, LWRA, LWRB\) each appear twice under one name"
    else:  # the whole of a two-subject file, resolved as one capture
        cap = read_capture(write_c3d(tmp_path / "two.c3d", list(SUBJECTS.items())))
        match = r"which could be Derrick:\w+ or Viktor:\w+"
    with pytest.raises(SubjectError, match=match) as err:
        landmarks.resolve(cap)
    assert str(err.value).startswith(cap.source.file + ": cannot tell its subjects apart") and "\n" not in str(err.value)


def _capture(names: list[str], pts: np.ndarray) -> Capture:
    src = read_capture(SAMPLES / "ktk_kinematics_tennis_serve.c3d").source
    return Capture("built", names, pts, np.isfinite(pts).all(axis=2), np.arange(len(pts)) / RATE, RATE, src)
