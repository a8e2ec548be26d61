"""The motion export: BVH, joint-angle CSV and OpenSim .mot of every method, checked by our own BVH reader,
by Blender's importer and by OpenSim, on every bundled sample."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from dsmc_testutil import ROOT, SAMPLES, dsmc

from pipeline.canonical import TrackRecord
from pipeline.config import ExportConfig, IngestConfig
from pipeline.export.motion import frame_times, postures
from pipeline.export.tables import DEGREE_PLACES, SECOND_PLACES, format_rows, length_places
from pipeline.formats import bvh
from pipeline.sim.bodies import body_tree, posed
from pipeline.sim.character import Character

METHODS = ("dsmc", "jacobian")
RUN = ["--set", "learn.samples=1500", "--set", "video.enabled=false", "--set", "run.max_duration_s=2.5",
       "--no-progress", "--quiet"]
PROBE = ROOT / "tests" / "tools" / "blender_bvh_probe.py"
#: How far an exported angle may lie from the recorded one: half its last printed place (and a rounding).
HALF_DEGREE_PLACE = 0.5 * 10.0**-DEGREE_PLACES + 1e-9


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """``dsmc run`` on every bundled sample (their first 2.5 s), exporting as it goes (``export.enabled``)."""
    tmp = tmp_path_factory.mktemp("export")
    proc = dsmc("run", str(SAMPLES), "--out", str(tmp / "out"), "--models", str(tmp / "models"), *RUN,
                "--set", "export.enabled=true")
    assert proc.returncode == 0, proc.stderr
    return tmp / "out"


@pytest.fixture(scope="module")
def character() -> Character:
    return Character.load("default")


def _captures(run_dir: Path) -> list[Path]:
    folders = sorted(p.parent for p in run_dir.glob("*/track.npz"))
    assert len(folders) == 6
    return folders


def _simulated(folder: Path, method: str, character: Character, times=None, *, centres: bool = False) -> np.ndarray:
    """``(F, K, 3)`` m: the world positions of the moving bodies at the export's frames (or ``times``),
    posed on the character from the recorded joint positions: their origins, or their joint centres."""
    record = TrackRecord.load(folder)
    t = frame_times(record, method, record.figure.rate_hz) if times is None else times
    tree = body_tree(character)
    T = posed(character, tree, postures(record, method, t))
    return tree.joint_centres(T) if centres else T[..., :3, 3]


def test_every_bvh_reads_back_to_the_simulated_bodies(run_dir, character):
    tree = body_tree(character)
    for folder in _captures(run_dir):
        record = TrackRecord.load(folder)
        for m in METHODS:
            cap = bvh.read(folder / "export" / f"{m}.bvh", IngestConfig(units="cm", drop_tpose="never"))
            assert sorted(cap.skeleton.joint_names) == sorted(tree.names)
            assert round(cap.rate_hz, 6) == round(record.figure.rate_hz, 6)
            # A BVH joint sits where its body turns: the body's joint centre (the torso's is at the waist).
            want = _simulated(folder, m, character, centres=True)
            got = cap.points[:, [cap.point_names.index(n) for n in tree.names]]
            assert got.shape == want.shape
            assert np.abs(got - want).max() < 1e-3, (folder.name, m)  # within 1 mm at every frame
            # ... and the recorded body poses themselves (30 Hz), from the joint positions recorded at 200 Hz.
            bt = record.methods[m].body_times
            recorded = record.methods[m].body_poses[:, tree.bodies, :3]
            assert np.abs(_simulated(folder, m, character, bt) - recorded).max() < 1e-3


def test_hinges_turn_about_one_channel_and_the_table_maps_every_dof(run_dir, character):
    folder = _captures(run_dir)[0]
    side = json.loads((folder / "export" / "dsmc.json").read_text())
    chans = side["channels"]
    assert set(chans) == set(character.dof_names)
    cap = bvh.read(folder / "export" / "dsmc.bvh", IngestConfig(units="cm", drop_tpose="never"))
    text = (folder / "export" / "dsmc.bvh").read_text()
    tree = body_tree(character)
    hinges = [k for k, t in enumerate(tree.joint_types) if t == "RevoluteJoint"]
    assert len(hinges) == 24  # per hand: the elbow, the forearm, two joints of each finger and of the thumb
    motion = np.loadtxt(text.split("Frame Time:")[1].split("\n", 1)[1].splitlines(), ndmin=2)
    # File columns: the root's 6, then 3 per joint in hierarchy order (depth first, children in order).
    assert side["bvh_joints"][0] == tree.names[0] and cap.skeleton.joint_names == tuple(side["bvh_joints"])
    for k in hinges:
        dof = character.dof_names[tree.dofs[k][0]]
        joint, channel, sign = chans[dof]["joint"], chans[dof]["channel"], chans[dof]["sign"]
        assert joint == tree.names[k] and channel.endswith("rotation") and sign in (-1, 1)
        col = 3 + 3 * _hierarchy_index(text, joint)
        block = motion[:, col: col + 3]
        assert np.abs(block[:, 1:]).max() < 1e-6, dof  # its first channel is its DoF, the other two stay 0
        q = postures(TrackRecord.load(folder), "dsmc", frame_times(TrackRecord.load(folder), "dsmc",
                                                                   side["rate_hz"]))[:, tree.dofs[k][0]]
        np.testing.assert_allclose(block[:, 0], sign * np.degrees(q), rtol=0, atol=HALF_DEGREE_PLACE)


def _hierarchy_index(text: str, joint: str) -> int:
    """The joint's place among the file's joints (its rotation channels' block), root 0."""
    names = [ln.split()[1] for ln in text.split("MOTION")[0].splitlines() if ln.strip().split()[:1] in (["ROOT"], ["JOINT"])]
    return names.index(joint)


def test_angle_tables(run_dir, character):
    folder = _captures(run_dir)[1]
    record = TrackRecord.load(folder)
    side = json.loads((folder / "export" / "jacobian.json").read_text())
    t = frame_times(record, "jacobian", side["rate_hz"])
    q = postures(record, "jacobian", t)
    lines = (folder / "export" / "jacobian_angles.csv").read_text().splitlines()
    assert lines[0].split(",") == ["time", *character.dof_names]
    table = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
    np.testing.assert_allclose(table[:, 0], t - t[0], rtol=0, atol=0.5 * 10.0**-SECOND_PLACES + 1e-12)
    np.testing.assert_allclose(table[:, 1:], np.degrees(q), rtol=0, atol=HALF_DEGREE_PLACE)
    # Printed to those places and no further, in the fewest characters: no trailing zero, no -0.
    cells = [c for row in lines[1:] for c in row.split(",")[1:]]
    assert not any(c == "-0" or "." in c and (len(c.split(".")[1]) > DEGREE_PLACES or c.endswith("0")) for c in cells)
    mot = (folder / "export" / "jacobian.mot").read_text().splitlines()
    head = mot[: mot.index("endheader") + 1]
    assert head[1:] == ["version=1", f"nRows={len(t)}", f"nColumns={len(character.dof_names) + 1}", "inDegrees=yes",
                        "endheader"]
    assert mot[len(head)].split("\t") == ["time", *character.dof_names]
    np.testing.assert_allclose(np.loadtxt(mot[len(head) + 1:], delimiter="\t", ndmin=2), table, rtol=1e-8, atol=1e-6)


def test_the_mot_opens_in_opensim(run_dir, character):
    opensim = pytest.importorskip("opensim", reason="the opensim package (dev extra) is not installed")
    opensim.Logger.removeFileSink()  # else it writes opensim.log into the working folder
    folder = _captures(run_dir)[2]
    path = folder / "export" / "dsmc.mot"
    n = int(path.read_text().split("nRows=")[1].split()[0])
    table = opensim.TimeSeriesTable(str(path))
    assert table.getNumRows() == n and table.getNumColumns() == len(character.dof_names)
    assert list(table.getColumnLabels()) == list(character.dof_names)
    times = np.array(table.getIndependentColumn())
    assert times[0] == 0.0 and np.all(np.diff(times) > 0)
    storage = opensim.Storage(str(path))
    assert storage.getSize() == n and storage.isInDegrees()


def test_blender_imports_the_bvh(run_dir, character, tmp_path):
    exe = shutil.which("blender")
    if exe is None:
        pytest.skip("Blender not found (Debian package `blender`: `make tools` installs it, as .ci/run does)")
    folder = next(f for f in _captures(run_dir) if f.name.startswith("cmu_13_26"))
    path = folder / "export" / "dsmc.bvh"
    out = tmp_path / "blender.json"
    wrists = ["left_hand", "right_hand"]
    proc = subprocess.run([exe, "-b", "--factory-startup", "--python", str(PROBE), "--", str(path), str(out), *wrists],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and out.is_file(), proc.stdout[-2000:] + proc.stderr[-2000:]
    got = json.loads(out.read_text())
    tree = body_tree(character)
    frames = json.loads((folder / "export" / "dsmc.json").read_text())["frames"]
    assert len(got["bones"]) == len(tree.names) and set(got["bones"]) == set(tree.names)
    assert got["frame_range"] == [1, frames]
    want = _simulated(folder, "dsmc", character, centres=True)
    for f, pos in got["positions"].items():
        for b in wrists:
            # Blender's importer turns the file's Y up into its Z up, in the file's units (cm).
            assert np.linalg.norm(np.array(pos[b]) / 100.0 - want[int(f) - 1, tree.names.index(b)]) < 0.01, (f, b)


def test_export_again_skips_failed_and_damaged_captures(run_dir, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    names = [f.name for f in _captures(copy)]
    (copy / names[0] / "track.npz").write_bytes(b"not a zip")
    (copy / names[1] / "track.npz").unlink()
    for f in (copy / names[2] / "export").iterdir():
        f.unlink()
    proc = dsmc("export", str(copy), "--format", "bvh,csv", "--method", "jacobian", "--no-progress")
    assert proc.returncode == 3, proc.stderr
    errors = proc.stderr.strip().splitlines()
    assert len(errors) == 2 and all(e.startswith("error: ") and "track.npz" in e for e in errors), errors
    assert sorted(p.name for p in (copy / names[2] / "export").iterdir()) == [
        "jacobian.bvh", "jacobian.json", "jacobian_angles.csv"]
    assert proc.stdout.strip().endswith(f"{len(names) - 2} of {len(names)} captures exported")
    # Exported again from track.npz, the files are the run's own, byte for byte: the run drew them from
    # what it stored (its rounded values), not from the simulation's own ones.
    for name in ("jacobian.bvh", "jacobian_angles.csv"):  # (its .json records the command's own config)
        assert (copy / names[2] / "export" / name).read_bytes() == (run_dir / names[2] / "export" / name).read_bytes()


def test_rows_print_each_column_to_its_places_in_the_fewest_characters():
    values = np.array([[-0.00004, 1.23456789, 2.5, 1e-12, -12.34567, 120.0], [0.0, -1.0, 3.99999, 0.1 + 0.2, 7.0, 1e7]])
    assert format_rows(values, [4, 4, 4, 6, 4, 0], ",") == "0,1.2346,2.5,0,-12.3457,120\n0,-1,4,0.3,7,10000000\n"
    assert format_rows(np.zeros((0, 3)), 4, ",") == ""
    assert [length_places(UNIT) for UNIT in (1.0, 100.0, 1000.0, 1 / 0.0254)] == [6, 4, 3, 5]  # m, cm, mm, inch


def test_export_settings(tmp_path):
    out = tmp_path / "out"
    proc = dsmc("run", str(SAMPLES / "pyomeca_markers.trc"), "--out", str(out), "--models", str(tmp_path / "m"), *RUN,
                "--set", "export.enabled=true", "--set", "export.formats=[csv]", "--set", "export.angles=rad", "--set", "export.rate_hz=50",
                "--set", "run.methods=[jacobian]")
    assert proc.returncode == 0, proc.stderr
    exported = out / "pyomeca_markers" / "export"
    assert sorted(p.name for p in exported.iterdir()) == ["jacobian.json", "jacobian_angles.csv"]
    table = np.loadtxt(exported.joinpath("jacobian_angles.csv").read_text().splitlines()[1:], delimiter=",", ndmin=2)
    assert np.allclose(np.diff(table[:, 0]), 0.02) and np.abs(table[:, 1:]).max() < 2 * np.pi  # radians
    # By default dsmc run exports nothing; dsmc export writes every method's files from track.npz.
    off = tmp_path / "off"
    proc = dsmc("run", str(SAMPLES / "pyomeca_markers.trc"), "--out", str(off), "--models", str(tmp_path / "m"), *RUN)
    assert proc.returncode == 0 and not (off / "pyomeca_markers" / "export").exists()
    proc = dsmc("export", str(off), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in (off / "pyomeca_markers" / "export").iterdir()) == sorted(
        f"{m}{ext}" for m in METHODS for ext in (".bvh", ".json", "_angles.csv", ".mot"))
    with pytest.raises(Exception, match="export.formats"):
        ExportConfig(formats=("fbx",))


@pytest.mark.parametrize("root", ["fixed", "free"])
def test_batched_posing_equals_darts_own_kinematics(root, tmp_path):
    """The exporters pose the bodies in numpy (pipeline.sim.kinematics.BodyFK): at random postures, and for
    a welded and a free root, every body's world transform is DART's within 1e-12."""
    text = (ROOT / "pipeline" / "characters" / "default.yaml").read_text()
    spec = tmp_path / "c.yaml"
    spec.write_text(text.replace("\nroot: fixed", f"\nroot: {root}"))
    ch = Character.load(str(spec))
    tree = body_tree(ch)
    Q = np.random.default_rng(0).uniform(-1.0, 1.0, (16, ch.n_dofs))
    fast = posed(ch, tree, Q)
    skel = ch.skeleton
    ref = []
    for q in Q:
        skel.setPositions(q)
        ref.append([skel.getBodyNode(int(i)).getWorldTransform().matrix() for i in tree.bodies])
    assert fast.shape == (16, len(tree.bodies), 4, 4)
    assert np.abs(fast - np.array(ref)).max() < 1e-12
