"""MCAP reader and capture writer: real captures through the official MCAP writers, and real edge files."""

from __future__ import annotations

import hashlib
import json
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from dsmc_testutil import SAMPLES, ids, shared_file, shared_files
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from mcap_ros2.writer import Writer as Ros2Writer
from scipy.spatial.transform import Rotation

from pipeline.canonical import Capture, Source
from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError, SchemaError
from pipeline.formats import mcapfile as fmt
from pipeline.formats import read_capture

BASE_NS = 1_700_000_000 * 10**9  # a realistic wall-clock epoch for the stamps we write
NS = 10**9

# -- ROS 2 message definitions, as rosbag2 stores them (the standard .msg texts) ------------------
SEP = "\n" + "=" * 80 + "\n"
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z"
VECTOR3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z"
QUAT = "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1"
POSE = "MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation"
TRANSFORM = "MSG: geometry_msgs/Transform\nVector3 translation\nQuaternion rotation"
TS_BODY = "std_msgs/Header header\nstring child_frame_id\nTransform transform"
MSGDEFS = {
    "geometry_msgs/msg/PoseStamped": SEP.join(["std_msgs/Header header\nPose pose", HEADER, TIME, POSE, POINT, QUAT]),
    "geometry_msgs/msg/PointStamped": SEP.join(["std_msgs/Header header\nPoint point", HEADER, TIME, POINT]),
    "geometry_msgs/msg/TransformStamped": SEP.join([TS_BODY, HEADER, TIME, TRANSFORM, VECTOR3, QUAT]),
    "tf2_msgs/msg/TFMessage": SEP.join(
        [
            "geometry_msgs/TransformStamped[] transforms",
            "MSG: geometry_msgs/TransformStamped\n" + TS_BODY,
            HEADER, TIME, TRANSFORM, VECTOR3, QUAT,
        ]
    ),
}


# -- source captures from the shipped samples ------------------------------------------------------
def _trc_capture() -> Capture:
    """pyomeca_markers.trc parsed with plain numpy: 93 frames, 51 markers, mm -> m, 100 Hz."""
    path = SAMPLES / "pyomeca_markers.trc"
    lines = path.read_text().splitlines()
    names = [n for n in lines[3].split(",")[2:] if n.strip()]
    rows = []
    for line in lines[5:]:
        cells = line.split(",")
        if cells[0].strip():
            rows.append([float(c) if c.strip() else np.nan for c in cells[1 : 2 + 3 * len(names)]])
    a = np.array(rows)
    pts = a[:, 1:].reshape(len(a), len(names), 3) * 0.001
    src = Source("trc", path.name, hashlib.sha256(path.read_bytes()).hexdigest(), "mm", 0.001, "z", len(a), "test", {})
    return Capture(path.stem, names, pts, np.isfinite(pts).all(axis=2), a[:, 0] - a[0, 0], 100.0, src)


@pytest.fixture(scope="module")
def trc() -> Capture:
    return _trc_capture()


@pytest.fixture(scope="module")
def trc_gappy(trc: Capture) -> Capture:
    """The TRC capture with occlusions: a few markers lose runs of frames (never all of a frame)."""
    valid = trc.valid.copy()
    for j in range(3, trc.n_points, 7):
        start = (j * 11) % (trc.n_frames - 20) + 1  # frame 0 stays complete, so point order is kept
        valid[start : start + 6 + j % 9, j] = False
    pts = np.where(valid[:, :, None], trc.points, np.nan)
    return Capture(trc.name, trc.point_names, pts, valid, trc.time, trc.rate_hz, trc.source)


def _stamp(t: float) -> int:
    return BASE_NS + round(t * 1e9)


def _ros_time(ns: int) -> dict:
    return {"sec": ns // NS, "nanosec": ns % NS}


def _latency(i: int) -> int:
    # Log times trail the stamps by a varying few ms, so a reader that used them would be caught.
    return 1_000_000 + (i * 7919) % 3_000_000


def _ros2_file(path: Path, write: Callable[[Ros2Writer, dict], None], chunk_size: int = 1 << 20) -> Path:
    with open(path, "wb") as fh:
        w = Ros2Writer(fh, chunk_size=chunk_size)
        schemas = {name: w.register_msgdef(name, text) for name, text in MSGDEFS.items()}
        write(w, schemas)
        w.finish()
    return path


def _write_pose_topics(cap: Capture, topic: Callable[[str], str]) -> Callable[[Ros2Writer, dict], None]:
    def write(w: Ros2Writer, schemas: dict) -> None:
        for i, t in enumerate(cap.time):
            ns = _stamp(t)
            for j, name in enumerate(cap.point_names):
                if not cap.valid[i, j]:
                    continue  # an occluded marker: the publisher sends nothing
                x, y, z = cap.points[i, j].tolist()
                msg = {
                    "header": {"stamp": _ros_time(ns), "frame_id": "world"},
                    "pose": {"position": {"x": x, "y": y, "z": z}, "orientation": {"w": 1.0}},
                }
                w.write_message(topic(name), schemas["geometry_msgs/msg/PoseStamped"], msg, log_time=ns + _latency(i))

    return write


def _tf(parent: str, child: str, ns: int, xyz, quat=(0.0, 0.0, 0.0, 1.0)) -> dict:
    return {
        "header": {"stamp": _ros_time(ns), "frame_id": parent},
        "child_frame_id": child,
        "transform": {
            "translation": dict(zip("xyz", map(float, xyz), strict=True)),
            "rotation": dict(zip("xyzw", map(float, quat), strict=True)),
        },
    }


def _assert_points(got: Capture, src: Capture, names: dict[str, str], atol: float = 0.0) -> None:
    """``got`` holds ``src``'s points (src name -> got name) on src's timeline; exact where atol is 0."""
    assert got.n_frames == src.n_frames
    np.testing.assert_allclose(got.time, src.time, rtol=0, atol=1e-9)
    for s_name, g_name in names.items():
        a, b = got.point(g_name), src.point(s_name)
        assert np.array_equal(got.valid[:, got.index(g_name)], src.valid[:, src.index(s_name)]), s_name
        if atol == 0:
            assert np.array_equal(a, b, equal_nan=True), s_name
        else:
            np.testing.assert_allclose(a, b, rtol=0, atol=atol, err_msg=s_name)


# -- ROS 2 (CDR) ------------------------------------------------------------------------------------
def test_ros2_pose_stamped_per_marker_topics(tmp_path, trc_gappy, cfg):
    path = _ros2_file(tmp_path / "poses.mcap", _write_pose_topics(trc_gappy, lambda n: f"/mocap/{n}/pose"))
    cap = read_capture(path, cfg)
    _assert_points(cap, trc_gappy, {n: f"/mocap/{n}/pose" for n in trc_gappy.point_names})
    assert cap.rate_hz == pytest.approx(100.0, rel=1e-6)
    src = cap.source
    assert (src.format, src.units, src.scale_to_m, src.up_axis, src.frames_in_file) == ("mcap", "m", 1.0, "z", 93)
    assert src.reader.startswith("mcap ") and "mcap-ros2-support" in src.reader
    assert src.extra["root_frame"] == "world" and src.extra["profile"] == "ros2"
    assert src.extra["schemas"]["/mocap/WRIST/pose"] == "geometry_msgs/msg/PoseStamped"
    assert src.extra["message_counts"]["/mocap/WRIST/pose"] == int(trc_gappy.valid[:, trc_gappy.index("WRIST")].sum())
    assert src.extra["samples_from_log_time"] == 0 and not cap.warnings


def test_ros2_tf_message_with_many_child_frames(tmp_path, trc_gappy, cfg):
    def write(w, schemas):
        for i, t in enumerate(trc_gappy.time):
            ns = _stamp(t)
            tfs = [
                _tf("world", n, ns, trc_gappy.points[i, j])
                for j, n in enumerate(trc_gappy.point_names)
                if trc_gappy.valid[i, j]
            ]
            w.write_message("/tf", schemas["tf2_msgs/msg/TFMessage"], {"transforms": tfs}, log_time=ns + _latency(i))

    cap = fmt.read(_ros2_file(tmp_path / "tf.mcap", write), cfg)
    assert cap.point_names == trc_gappy.point_names  # first-appearance order = the publisher's order
    _assert_points(cap, trc_gappy, {n: n for n in trc_gappy.point_names})
    assert cap.source.extra["frames"]["WRIST"] == "world" and cap.source.extra["root_frame"] == "world"
    assert cap.source.extra["topics"] == ["/tf"]


def test_ros2_point_stamped_without_stamps_and_transform_stamped(tmp_path, trc, cfg):
    """PointStamped with zero stamps falls back to log time; TransformStamped is one child frame."""
    pts, tfs = trc.point_names[:4], trc.point_names[4:8]

    def write(w, schemas):
        for i, t in enumerate(trc.time):
            ns = _stamp(t)
            for j, n in enumerate(pts):
                x, y, z = trc.points[i, j].tolist()
                msg = {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "world"}, "point": {"x": x, "y": y, "z": z}}
                w.write_message(f"/points/{n}", schemas["geometry_msgs/msg/PointStamped"], msg, log_time=ns)
            for n in tfs:
                msg = _tf("/world", n, ns, trc.points[i, trc.index(n)])  # a ROS 1 style leading slash
                w.write_message(f"/bodies/{n}", schemas["geometry_msgs/msg/TransformStamped"], msg, log_time=ns + 5)

    cap = fmt.read(_ros2_file(tmp_path / "mixed.mcap", write), cfg)
    _assert_points(cap, trc, {n: f"/points/{n}" for n in pts} | {n: n for n in tfs})
    assert cap.source.extra["samples_from_log_time"] == 4 * trc.n_frames
    assert cap.source.extra["root_frame"] == "world"
    assert any("log time was used" in w for w in cap.warnings)


def _segment_frame(cap: Capture) -> tuple[np.ndarray, np.ndarray]:
    """A pelvis frame from real markers: origin between the ASIS, axes from ASIS and PSIS: (T, 3), (T, 3, 3)."""
    a, b, c = (cap.point(n) for n in ("ASISl", "ASISr", "PSISl"))
    origin = (a + b) / 2
    e1 = (a - b) / np.linalg.norm(a - b, axis=1, keepdims=True)
    e3 = np.cross(e1, c - b)
    e3 /= np.linalg.norm(e3, axis=1, keepdims=True)
    return origin, np.stack([e1, np.cross(e3, e1), e3], axis=2)


def test_ros2_tf_chains_compose_to_the_root(tmp_path, trc, cfg):
    """map -(static)-> world -> pelvis -> markers; a missing pelvis transform makes its markers gaps."""
    origin, rot = _segment_frame(trc)
    quats = Rotation.from_matrix(rot).as_quat()
    s_rot = Rotation.from_euler("z", 30, degrees=True)
    s_t = np.array([1.5, -2.0, 0.1])
    s_mat = s_rot.as_matrix()
    markers = [n for n in trc.point_names if n not in ("ASISl", "ASISr", "PSISl")][:20]
    missing = set(range(10, 15))  # frames where the pelvis tracker drops out

    def write(w, schemas):
        static = _tf("map", "world", BASE_NS, s_t, s_rot.as_quat())
        w.write_message("/tf_static", schemas["tf2_msgs/msg/TFMessage"], {"transforms": [static]}, log_time=BASE_NS)
        for i, t in enumerate(trc.time):
            ns = _stamp(t)
            tfs = [] if i in missing else [_tf("world", "pelvis", ns, origin[i], quats[i])]
            for n in markers:
                local = rot[i].T @ (trc.point(n)[i] - origin[i])
                tfs.append(_tf("pelvis", n, ns, local))
            w.write_message("/tf", schemas["tf2_msgs/msg/TFMessage"], {"transforms": tfs}, log_time=ns)

    cap = fmt.read(_ros2_file(tmp_path / "chain.mcap", write), cfg)
    keep = np.array([i not in missing for i in range(trc.n_frames)])
    for n in markers:
        expect = np.where(keep[:, None], trc.point(n) @ s_mat.T + s_t, np.nan)
        np.testing.assert_allclose(cap.point(n), expect, rtol=0, atol=1e-9, err_msg=n)
    pelvis = np.where(keep[:, None], origin @ s_mat.T + s_t, np.nan)
    np.testing.assert_allclose(cap.point("pelvis"), pelvis, rtol=0, atol=1e-12)
    assert cap.valid[:, cap.index("world")].all()  # a static frame holds at every stamp
    np.testing.assert_allclose(cap.point("world")[0], s_t)
    extra = cap.source.extra
    assert extra["root_frame"] == "map" and extra["static_frames"] == ["world"]
    assert extra["frames"] == {"world": "map", "pelvis": "world", **{n: "pelvis" for n in markers}}
    assert cap.n_frames == trc.n_frames  # the static stamp does not add a frame
    assert any(f"{len(markers) * len(missing)} samples" in w and "no interpolation" in w for w in cap.warnings)


def test_ros2_undecodable_messages_are_skipped_and_reported(tmp_path, trc, cfg):
    def write(w, schemas):
        _write_pose_topics(trc, lambda n: f"/m/{n}")(w, schemas)

    path = _ros2_file(tmp_path / "some_bad.mcap", write)
    # The same poses plus a channel whose messages are garbage bytes, through the plain mcap writer.
    with open(tmp_path / "bad.mcap", "wb") as fh:
        w = McapWriter(fh)
        w.start(profile="ros2")
        sid = w.register_schema("geometry_msgs/msg/PoseStamped", "ros2msg", MSGDEFS["geometry_msgs/msg/PoseStamped"].encode())
        cid = w.register_channel("/broken", "cdr", sid)
        good = w.register_channel("/good", "cdr", sid)
        with open(path, "rb") as src:
            for *_, msg in make_reader(src).iter_messages(topics=["/m/WRIST"]):
                w.add_message(good, msg.log_time, msg.data, msg.publish_time)
                w.add_message(cid, msg.log_time, msg.data[: len(msg.data) // 3], msg.publish_time)
        w.finish()
    cap = fmt.read(tmp_path / "bad.mcap", cfg)
    assert cap.point_names == ("/good",)
    np.testing.assert_array_equal(cap.point("/good"), trc.point("WRIST"))
    assert any(f"{trc.n_frames} of {trc.n_frames} messages on /broken could not be decoded" in w for w in cap.warnings)


def test_ros2_bag_without_supported_topics_lists_what_it_found(tmp_path, cfg):
    path = tmp_path / "chatter.mcap"
    with open(path, "wb") as fh:
        w = Ros2Writer(fh)
        schema = w.register_msgdef("std_msgs/msg/String", "string data")
        for i in range(5):
            w.write_message("/chatter", schema, {"data": f"hello {i}"}, log_time=BASE_NS + i)
        w.finish()
    with pytest.raises(CaptureFormatError, match=r"no supported channel; found /chatter \[std_msgs/msg/String \(cdr\), 5 msgs\]"):
        fmt.read(path, cfg)


def test_transform_cycles_are_dropped_with_a_warning(tmp_path, trc, cfg):
    def write(w, schemas):
        for i, t in enumerate(trc.time):
            ns = _stamp(t)
            tfs = [_tf("a", "b", ns, (1, 0, 0)), _tf("b", "a", ns, (0, 1, 0)), _tf("world", "WRIST", ns, trc.point("WRIST")[i])]
            w.write_message("/tf", schemas["tf2_msgs/msg/TFMessage"], {"transforms": tfs}, log_time=ns)

    cap = fmt.read(_ros2_file(tmp_path / "cycle.mcap", write), cfg)
    assert cap.point_names == ("WRIST",) and np.array_equal(cap.point("WRIST"), trc.point("WRIST"))
    assert any("cycle" in w and "b, a" in w for w in cap.warnings)


# -- Foxglove (JSON and protobuf) --------------------------------------------------------------------
def _fox_time(ns: int) -> dict:
    return {"sec": ns // NS, "nsec": ns % NS}


def test_foxglove_json_transforms_poses_and_points(tmp_path, trc_gappy, cfg):
    names = trc_gappy.point_names
    tf_names, pose_names, array_names, point_names = names[:20], names[20:30], names[30:40], names[40:]
    path = tmp_path / "fox.mcap"
    with open(path, "wb") as fh:
        w = McapWriter(fh)
        w.start()

        def schema(name: str) -> int:
            return w.register_schema(name, "jsonschema", json.dumps({"title": name, "type": "object"}).encode())

        tf_ch = w.register_channel("/tf", "json", schema("foxglove.FrameTransforms"))
        pose_sid, point_sid = schema("foxglove.PoseInFrame"), schema("foxglove.Point3InFrame")
        pose_ch = {n: w.register_channel(f"/pose/{n}", "json", pose_sid) for n in pose_names}
        point_ch = {n: w.register_channel(f"/pt/{n}", "json", point_sid) for n in point_names}
        array_ch = w.register_channel("/cluster", "json", schema("foxglove.PosesInFrame"))
        for i, t in enumerate(trc_gappy.time):
            ns = _stamp(t)

            def xyz(n: str, i: int = i) -> dict:
                return dict(zip("xyz", trc_gappy.point(n)[i].tolist(), strict=True))

            def ok(n: str, i: int = i) -> bool:
                return bool(trc_gappy.valid[i, trc_gappy.index(n)])

            tfs = [
                {"timestamp": _fox_time(ns), "parent_frame_id": "lab", "child_frame_id": n, "translation": xyz(n),
                 "rotation": {"x": 0, "y": 0, "z": 0, "w": 1}}
                for n in tf_names if ok(n)
            ]
            w.add_message(tf_ch, ns + _latency(i), json.dumps({"transforms": tfs}).encode(), ns)
            for n in pose_names:
                if ok(n):
                    msg = {"timestamp": _fox_time(ns), "frame_id": "lab", "pose": {"position": xyz(n), "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}
                    w.add_message(pose_ch[n], ns + _latency(i), json.dumps(msg).encode(), ns)
            for n in point_names:
                if ok(n):
                    msg = {"timestamp": _fox_time(ns), "frame_id": "lab", "point": xyz(n)}
                    w.add_message(point_ch[n], ns + _latency(i), json.dumps(msg).encode(), ns)
            # A PosesInFrame has no gaps of its own: a NaN pose marks the occluded marker.
            poses = [{"position": xyz(n) if ok(n) else {"x": float("nan"), "y": 0.0, "z": 0.0},
                      "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}} for n in array_names]
            msg = {"timestamp": _fox_time(ns), "frame_id": "lab", "poses": poses}
            w.add_message(array_ch, ns + _latency(i), json.dumps(msg).encode(), ns)
        w.finish()
    cap = fmt.read(path, cfg)
    expect = (
        {n: n for n in tf_names}
        | {n: f"/pose/{n}" for n in pose_names}
        | {n: f"/pt/{n}" for n in point_names}
        | {n: f"/cluster[{k}]" for k, n in enumerate(array_names)}
    )
    _assert_points(cap, trc_gappy, expect)
    assert cap.source.extra["root_frame"] == "lab"
    assert cap.source.extra["schemas"]["/cluster"] == "foxglove.PosesInFrame"


def test_foxglove_protobuf_transforms_and_poses(tmp_path, trc_gappy, cfg):
    pytest.importorskip("foxglove_schemas_protobuf")
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
    from mcap_protobuf.writer import Writer as ProtoWriter

    names = trc_gappy.point_names
    tf_names, pose_names = names[:30], names[30:]
    path = tmp_path / "fox_pb.mcap"
    with open(path, "wb") as fh:
        w = ProtoWriter(fh)
        for i, t in enumerate(trc_gappy.time):
            ns = _stamp(t)
            msg = FrameTransforms()
            for n in tf_names:
                if trc_gappy.valid[i, trc_gappy.index(n)]:
                    tr = msg.transforms.add(parent_frame_id="lab", child_frame_id=n)
                    tr.timestamp.FromNanoseconds(ns)
                    x, y, z = trc_gappy.point(n)[i].tolist()
                    tr.translation.x, tr.translation.y, tr.translation.z = x, y, z
                    tr.rotation.w = 1.0
            w.write_message("/tf", msg, log_time=ns + _latency(i), publish_time=ns)
            poses = PosesInFrame(frame_id="lab")
            poses.timestamp.FromNanoseconds(ns)
            for n in pose_names:
                p = poses.poses.add()
                x, y, z = trc_gappy.point(n)[i].tolist()  # NaN where occluded
                p.position.x, p.position.y, p.position.z = x, y, z
                p.orientation.w = 1.0
            w.write_message("/cluster", poses, log_time=ns + _latency(i), publish_time=ns)
        w.finish()
    cap = fmt.read(path, cfg)
    _assert_points(cap, trc_gappy, {n: n for n in tf_names} | {n: f"/cluster[{k}]" for k, n in enumerate(pose_names)})
    assert "protobuf" in cap.source.reader
    assert cap.source.extra["encodings"] == {"/cluster": "protobuf", "/tf": "protobuf"}


# -- ROS 1 -------------------------------------------------------------------------------------------
@pytest.mark.shared
def test_ros1_crate_files_read_their_static_tf_as_a_short_capture(cfg):
    """The mcap crate's ROS 1 /tf: one base_link -> radar transform, re-sent at ~100 Hz for 7.8 s."""
    a = fmt.read(shared_file("mcap/mcap_crate/compressed.mcap"), cfg)
    b = fmt.read(shared_file("mcap/mcap_crate/uncompressed.mcap"), cfg)
    for cap in (a, b):
        assert cap.point_names == ("radar",) and cap.n_frames == 774 and cap.valid.all()
        assert np.array_equal(np.unique(cap.points.reshape(-1, 3), axis=0), [[3.835, 0.0, 0.0]])
        assert cap.source.extra["root_frame"] == "base_link" and cap.source.extra["profile"] == "ros1"
        assert cap.rate_hz == pytest.approx(99.35, abs=0.05)
        assert "/diagnostics" in cap.source.extra["skipped_channels"]
    assert np.array_equal(a.time, b.time) and np.array_equal(a.points, b.points)
    # Our struct decoder agrees with the official ROS 1 decoder on every stamp.
    ros1 = pytest.importorskip("mcap_ros1.decoder")
    with open(shared_file("mcap/mcap_crate/compressed.mcap"), "rb") as fh:
        reader = make_reader(fh, decoder_factories=[ros1.DecoderFactory()])
        stamps = sorted(
            t.header.stamp.secs * NS + t.header.stamp.nsecs
            for *_, m in reader.iter_decoded_messages(topics=["/tf"])
            for t in m.transforms
        )
    np.testing.assert_allclose(a.time, (np.array(stamps) - stamps[0]) / 1e9, rtol=0, atol=0)


def test_ros1_pose_stamped_from_the_official_writer(tmp_path, trc_gappy, cfg):
    pytest.importorskip("mcap_ros1")
    from mcap_ros1._vendor.genpy import dynamic
    from mcap_ros1.writer import Writer as Ros1Writer

    text = SEP.join(
        [
            "Header header\nPose pose",
            "MSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id",
            POSE,
            POINT,
            "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w",
        ]
    )
    pose_type = dynamic.generate_dynamic("geometry_msgs/PoseStamped", text)["geometry_msgs/PoseStamped"]
    names = trc_gappy.point_names[:12]
    path = tmp_path / "ros1.mcap"
    with open(path, "wb") as fh:
        w = Ros1Writer(fh)
        for i, t in enumerate(trc_gappy.time):
            ns = _stamp(t)
            for n in names:
                if trc_gappy.valid[i, trc_gappy.index(n)]:
                    m = pose_type()
                    m.header.stamp.secs, m.header.stamp.nsecs = divmod(ns, NS)
                    m.header.frame_id = "world"
                    m.pose.position.x, m.pose.position.y, m.pose.position.z = trc_gappy.point(n)[i].tolist()
                    m.pose.orientation.w = 1.0
                    w.write_message(f"/vicon/{n}", m, log_time=ns + _latency(i))
        w.finish()
    cap = fmt.read(path, cfg)
    _assert_points(cap, trc_gappy, {n: f"/vicon/{n}" for n in names})
    assert "built-in ROS 1 decoder" in cap.source.reader


# -- our own capture MCAP ------------------------------------------------------------------------------
def test_own_format_round_trip_exact_with_gaps(tmp_path, trc_gappy, cfg):
    path = fmt.write_capture_mcap(trc_gappy, tmp_path / "out" / "capture.mcap")
    back = fmt.read(path, cfg)
    assert back.equals(trc_gappy)
    assert [p.name for p in path.parent.iterdir()] == ["capture.mcap"]  # no temporary file left
    # The Foxglove /tf channel carries the same positions (what a viewer shows).
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().library.startswith("dsmc-pipeline")
        frames = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/tf"])]
    assert len(frames) == trc_gappy.n_frames
    j = trc_gappy.index("WRIST")
    wrist = [next((tf for tf in f["transforms"] if tf["child_frame_id"] == "WRIST"), None) for f in frames]
    assert [w is not None for w in wrist] == trc_gappy.valid[:, j].tolist()
    got = np.array([[w["translation"][k] for k in "xyz"] for w in wrist if w is not None])
    assert np.array_equal(got, trc_gappy.points[trc_gappy.valid[:, j], j])


def test_own_format_round_trip_of_shipped_samples_via_read_capture(tmp_path, cfg):
    """Captures from the real TRC/CSV/BVH readers (incl. real gaps and a BVH skeleton) round-trip exactly."""
    for sample in ("pyomeca_markers.csv", "cmu_12_01_walk.bvh"):
        cap = read_capture(SAMPLES / sample)
        path = fmt.write_capture_mcap(cap, tmp_path / f"{cap.name}.mcap")
        back = read_capture(path, cfg)
        assert back.equals(cap), sample
    assert not read_capture(SAMPLES / "pyomeca_markers.csv").valid.all()  # the CSV has real gaps
    assert back.skeleton is not None and back.skeleton.rotations.shape[1] == len(back.skeleton.joint_names)


def test_own_format_overwrites_atomically_and_ignores_ingest_overrides(tmp_path, trc):
    path = tmp_path / "c.mcap"
    path.write_bytes(b"old contents")
    fmt.write_capture_mcap(trc, path)
    back = fmt.read(path, IngestConfig(units="cm", rate_hz=50.0))
    assert back.rate_hz == trc.rate_hz and np.array_equal(back.points, trc.points)
    assert back.warnings[-1].startswith("ingest.units, ingest.rate_hz ignored")


def test_own_format_version_is_checked(tmp_path, trc, cfg, monkeypatch):
    from pipeline.formats.mcapfile import capture_channel

    monkeypatch.setattr(capture_channel, "MCAP_SCHEMA_VERSION", 2)
    path = fmt.write_capture_mcap(trc, tmp_path / "future.mcap")
    monkeypatch.undo()
    with pytest.raises(SchemaError, match="version '2' is not supported"):
        fmt.read(path, cfg)


# -- config: topics, rate, units, axes ----------------------------------------------------------------
@pytest.fixture(scope="module")
def tf_file(tmp_path_factory, trc) -> Path:
    def write(w, schemas):
        for i, t in enumerate(trc.time):
            ns = _stamp(t)
            tfs = [_tf("world", n, ns, trc.points[i, j]) for j, n in enumerate(trc.point_names[:10])]
            w.write_message("/tf", schemas["tf2_msgs/msg/TFMessage"], {"transforms": tfs}, log_time=ns)
        _write_pose_topics(trc, lambda n: f"/pose/{n}")(w, schemas)

    return _ros2_file(tmp_path_factory.mktemp("tf") / "mixed.mcap", write)


def test_mcap_topics_selects_topics_and_frames(tf_file, trc):
    a, b = trc.point_names[0], trc.point_names[20]
    cap = fmt.read(tf_file, IngestConfig(mcap_topics=(a, f"pose/{b}")))  # the leading slash is optional
    assert cap.point_names == (a, f"/pose/{b}")
    _assert_points(cap, trc, {a: a, b: f"/pose/{b}"})
    assert fmt.read(tf_file, IngestConfig(mcap_topics=("/tf",))).point_names == trc.point_names[:10]
    with pytest.raises(CaptureFormatError, match="mcap_topics names /nope, not in the file; topics: "):
        fmt.read(tf_file, IngestConfig(mcap_topics=("/nope",)))


def test_units_up_axis_and_rate_overrides(tf_file, trc):
    cap = fmt.read(tf_file, IngestConfig(units="mm", up_axis="y", rate_hz=120.0))
    j = cap.index(trc.point_names[0])
    x, y, z = (trc.points[:, 0, k] for k in range(3))
    np.testing.assert_allclose(cap.points[:, j], np.stack([x, -z, y], axis=1) * 0.001, rtol=1e-15)
    assert (cap.source.units, cap.source.up_axis, cap.rate_hz) == ("mm (config)", "y", 120.0)
    assert any("replaced by 120 Hz (config)" in w for w in cap.warnings)


def test_a_single_stamp_needs_a_configured_rate(tmp_path, trc):
    def write(w, schemas):
        tfs = [_tf("world", n, BASE_NS, trc.points[0, j]) for j, n in enumerate(trc.point_names)]
        w.write_message("/tf_static", schemas["tf2_msgs/msg/TFMessage"], {"transforms": tfs}, log_time=BASE_NS)

    path = _ros2_file(tmp_path / "static.mcap", write)
    with pytest.raises(CaptureFormatError, match="single time stamp.*set ingest.rate_hz"):
        fmt.read(path, IngestConfig())
    cap = fmt.read(path, IngestConfig(rate_hz=100.0))
    assert cap.n_frames == 1 and np.array_equal(cap.points[0], trc.points[0])


# -- faults: real edge files, truncation, garbage, memory ----------------------------------------------
SHARED_MCAP = shared_files("mcap/**/*.mcap")


@pytest.mark.shared
@pytest.mark.parametrize("path", SHARED_MCAP, ids=ids(SHARED_MCAP))
def test_every_shared_mcap_gives_a_capture_or_a_clean_error(path, cfg):
    try:
        cap = read_capture(path, cfg)
    except CaptureFormatError as exc:
        assert "\n" not in str(exc) and str(exc).startswith(str(path))
        if path.name == "talker.mcap":
            assert "/topic [std_msgs/msg/String (cdr)" in str(exc) and "no supported channel" in str(exc)
        if path.parent.name == "wrong_rmw_test":
            assert "(wrong_format)" in str(exc)
    else:
        assert isinstance(cap, Capture) and cap.n_frames > 0


@pytest.mark.shared
def test_unclosed_chunk_fails_cleanly_in_little_memory(cfg):
    path = shared_file("mcap/edge/chunk_not_closed.mcap")  # declares an 18-exabyte chunk
    tracemalloc.start()
    try:
        with pytest.raises(CaptureFormatError, match="ends early"):
            fmt.read(path, cfg)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50 << 20


def test_truncated_copies_fail_cleanly_or_parse_correctly(tmp_path, trc_gappy, cfg):
    own = fmt.write_capture_mcap(trc_gappy, tmp_path / "own.mcap").read_bytes()
    names = trc_gappy.point_names[:15]
    sub = Capture("s", names, trc_gappy.points[:, :15], trc_gappy.valid[:, :15], trc_gappy.time, 100.0, trc_gappy.source)
    ros = _ros2_file(tmp_path / "ros.mcap", _write_pose_topics(sub, lambda n: f"/{n}"), chunk_size=4096).read_bytes()
    for label, data in (("own", own), ("ros", ros)):
        cuts = sorted({8, 9, 30, 200, *(len(data) * k // 10 for k in range(1, 10)), len(data) - 40, len(data) - 1})
        outcomes = []
        for cut in cuts:
            p = tmp_path / f"{label}_{cut}.mcap"
            p.write_bytes(data[:cut])
            try:
                cap = fmt.read(p, cfg)
            except CaptureFormatError as exc:
                assert "\n" not in str(exc)
                outcomes.append("error")
                continue
            outcomes.append("parsed")
            if label == "own":
                assert np.array_equal(cap.points, trc_gappy.points, equal_nan=True)
                assert cap.name == trc_gappy.name and cap.source == trc_gappy.source
            else:  # the messages before the cut: a prefix of frames, each sample exact
                assert any("ends early" in w or "cut short" in w for w in cap.warnings)
                t = cap.time.shape[0]
                assert t <= sub.n_frames
                for n in cap.point_names:
                    col = cap.point(n)
                    ref = sub.point(n.lstrip("/"))[:t]
                    ok = cap.valid[:, cap.index(n)]
                    assert np.array_equal(col[ok], ref[ok])
        assert "error" in outcomes and "parsed" in outcomes, (label, outcomes)


@pytest.mark.parametrize(
    "make",
    [
        lambda: np.random.default_rng(0).bytes(4096),
        lambda: b"\x89MCAP0\r\n" + np.random.default_rng(1).bytes(4096),
        lambda: b"\x89MCAP0\r\n\x01" + (2**63).to_bytes(8, "little") + b"\x00" * 64,
        lambda: b"\x89MCAP0\r\n",
        lambda: b"not an mcap file at all\n" * 40,
    ],
    ids=["random", "magic_then_random", "huge_header", "magic_only", "text"],
)
def test_garbage_is_a_clean_error(tmp_path, cfg, make):
    path = tmp_path / "garbage.mcap"
    path.write_bytes(make())
    with pytest.raises(CaptureFormatError) as info:
        read_capture(path, cfg)
    assert "\n" not in str(info.value)


def test_a_hostile_ros2_definition_is_refused_before_decoding(tmp_path, cfg):
    """A TFMessage of 2e9 one-byte arrays: mcap_ros2 would build every one from a 4-byte message
    (a byte array read past the end is empty, not an error), for hours; the definition is refused first."""
    path = tmp_path / "hostile.mcap"
    with open(path, "wb") as fh:
        w = McapWriter(fh)
        w.start(profile="ros2")
        text = "pkg/Foo[2000000000] transforms" + SEP + "MSG: pkg/Foo\nuint8[1] a\n"
        sid = w.register_schema("tf2_msgs/msg/TFMessage", "ros2msg", text.encode())
        cid = w.register_channel("/tf", "cdr", sid)
        w.add_message(cid, BASE_NS, b"\x00\x01\x00\x00", BASE_NS)
        w.finish()
    with pytest.raises(CaptureFormatError, match="TFMessage is not the standard definition"):
        fmt.read(path, cfg)


def test_scattered_samples_cannot_ask_for_a_huge_dense_capture(tmp_path):
    """1000 frames, each seen once at its own stamp, would be a 1000 x 1000 capture."""

    def write(w, schemas):
        for k in range(1000):
            msg = {"transforms": [_tf("world", f"f{k}", BASE_NS + k * 1000, (k, 0, 0))]}
            w.write_message("/tf", schemas["tf2_msgs/msg/TFMessage"], msg, log_time=BASE_NS + k)

    path = _ros2_file(tmp_path / "scattered.mcap", write)
    with pytest.raises(CaptureFormatError, match="over ingest.max_memory_mb"):
        fmt.read(path, IngestConfig(max_memory_mb=64))
    assert fmt.read(path, IngestConfig(mcap_topics=("f1", "f2"))).n_frames == 2


def test_module_imports_the_mcap_library_not_itself():
    import mcap.stream_reader

    from pipeline.formats.mcapfile import records

    assert fmt.__name__ == "pipeline.formats.mcapfile"
    assert records.StreamReader is mcap.stream_reader.StreamReader


def test_decoders_plug_into_the_mcap_reader(tf_file, trc):
    """Our DecoderFactory plug-ins decode through mcap's own reader: ROS 2 /tf and poses -> samples."""
    from mcap.records import Schema

    from pipeline.formats.mcapfile.decoders import FACTORIES, Ros2DecoderFactory

    firsts: dict[str, list] = {}
    with open(tf_file, "rb") as fh:
        reader = make_reader(fh, decoder_factories=list(FACTORIES))
        n = sum(reader.get_summary().statistics.channel_message_counts.values())
        decoded = 0
        for _, channel, _, samples in reader.iter_decoded_messages():
            decoded += 1
            firsts.setdefault(channel.topic, samples)
    assert decoded == n  # every channel found its decoder
    ns, names = _stamp(trc.time[0]), trc.point_names
    want_tf = [("T", m, "world", ns, *trc.points[0, j].tolist(), 0.0, 0.0, 0.0, 1.0) for j, m in enumerate(names[:10])]
    assert np.array_equal(np.array([s[3:] for s in firsts["/tf"]]), np.array([s[3:] for s in want_tf]), equal_nan=True)
    assert [s[:3] for s in firsts["/tf"]] == [s[:3] for s in want_tf]
    (pose,) = firsts[f"/pose/{names[0]}"]
    assert pose[:4] == ("P", None, "world", ns) and np.array_equal(pose[4:], trc.points[0, 0])
    other = Schema(id=1, name="std_msgs/msg/String", encoding="ros2msg", data=b"string data")
    assert Ros2DecoderFactory().decoder_for("cdr", other) is None
    assert Ros2DecoderFactory().explain("cdr", other) == "std_msgs/msg/String (cdr)"
