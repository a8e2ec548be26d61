"""Tracking-results MCAP for Foxglove: write_track_mcap / read_track_mcap_summary."""

from __future__ import annotations

import dataclasses
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set

from pipeline.canonical import CaptureFigure, MethodTrack, TrackRecord
from pipeline.export.foxglove import read_track_mcap_summary, write_track_mcap

S, BODIES, METHODS, SIDES = 50, ("torso", "upper_arm", "forearm"), ("dsmc", "jacobian"), ("left", "right")
N_TARGETS = 4
#: The official Foxglove types of the channels a track file holds.
FOXGLOVE_TYPES = {
    "foxglove.FrameTransforms": FrameTransforms,
    "foxglove.PoseInFrame": PoseInFrame,
    "foxglove.SceneUpdate": SceneUpdate,
}


def _track(seed: int = 0) -> TrackRecord:
    """A synthetic record: two methods of three bodies, both arms, one segment each."""
    rng = np.random.default_rng(seed)
    t = 0.25 + np.arange(S) / 100.0
    methods = {}
    for k, m in enumerate(METHODS):
        q = rng.normal(size=(S, len(BODIES), 4))
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        poses = np.concatenate([rng.normal(size=(S, len(BODIES), 3)), q], axis=-1)
        joints = np.zeros((S, 2))
        methods[m] = MethodTrack("ok", "", BODIES, ("a", "b"), t.copy(), joints, joints,
                                 {s: rng.normal(size=(S, 3)) + k for s in SIDES}, t.copy(), poses)
    captured = {s: [(t.copy(), rng.normal(size=(S, 3)))] for s in SIDES}
    targets = {s: [(np.linspace(0.3, 0.7, N_TARGETS), rng.normal(size=(N_TARGETS, 3)))] for s in SIDES}
    figure = CaptureFigure(t[:1], np.zeros((1, 0, 3)), np.zeros((1, 0, 3)), (), (), (), 100.0)
    return TrackRecord("synthetic", "stick", methods, captured, targets, figure, {s: 0.6 for s in SIDES},
                       {s: [0.0, 0.0, 1.4] for s in SIDES}, {s: [0] for s in SIDES}, {s: [10.0] for s in SIDES})


def _f32(a: np.ndarray) -> np.ndarray:
    """What the file holds of the record's coordinates: each the nearest float32 (as a double)."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def _view(r: TrackRecord) -> dict:
    """The record's paths as plain dicts: what the file's messages must hold."""
    def path(t, p):
        return {"times": t, "points": _f32(p)}

    return {
        "methods": {m: {"body_times": x.body_times, "body_poses": x.body_poses,
                        "paths": {s: path(x.times, e) for s, e in x.end_points.items()}} for m, x in r.methods.items()},
        "captured": {s: path(*segs[0]) for s, segs in r.captured.items()},
        "targets": {s: path(*segs[0]) for s, segs in r.targets.items()},
    }


def _with_method(r: TrackRecord, method: str, **changes) -> TrackRecord:
    return dataclasses.replace(r, methods={**r.methods, method: dataclasses.replace(r.methods[method], **changes)})


def _as_dict(m) -> dict:
    """A decoded protobuf message as Foxglove's JSON form: every field (defaults too), enums as ints,
    Timestamp and Duration as ``{sec, nsec}``."""
    if m.DESCRIPTOR.full_name in ("google.protobuf.Timestamp", "google.protobuf.Duration"):
        return {"sec": m.seconds, "nsec": m.nanos}
    out = {}
    for f in m.DESCRIPTOR.fields:
        v = getattr(m, f.name)
        if f.message_type is not None:
            out[f.name] = [_as_dict(x) for x in v] if f.is_repeated else _as_dict(v)
        else:
            out[f.name] = list(v) if f.is_repeated else v
    return out


def _messages(path: Path) -> dict[str, list[tuple[int, str, dict]]]:
    """topic -> [(log time, schema name, message as a dict)] in file order, decoded by mcap-protobuf-support
    from the schemas in the file."""
    out: dict[str, list] = defaultdict(list)
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, msg, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
            assert decoded.DESCRIPTOR.full_name == schema.name
            assert msg.publish_time == msg.log_time
            out[channel.topic].append((msg.log_time, schema.name, _as_dict(decoded)))
    return out


def _ns(stamp: dict) -> int:
    return stamp["sec"] * 1_000_000_000 + stamp["nsec"]


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> tuple[dict, Path]:
    record = _track()
    path = write_track_mcap(tmp_path_factory.mktemp("track") / "sub" / "t.mcap", record)
    return _view(record), path


def _expected_topics() -> dict[str, tuple[str, int]]:
    topics = {"/tf": ("foxglove.FrameTransforms", S), "/paths": ("foxglove.SceneUpdate", 1)}
    for src in (*METHODS, "captured"):
        for s in SIDES:
            topics[f"/{src}/{s}/end_point"] = ("foxglove.PoseInFrame", S)
    return topics


def test_summary_topics_schemas_meta(written):
    track, path = written
    summary = read_track_mcap_summary(path)
    want = _expected_topics()
    assert summary["topics"] == {k: n for k, (_, n) in want.items()}
    assert summary["schemas"] == {k: sc for k, (sc, _) in want.items()}
    meta = summary["meta"]
    assert meta["schema"] == "dsmc.track.mcap" and meta["schema_version"] == 1 and meta["name"] == "synthetic"
    assert meta["capture"] == "synthetic" and meta["character"] == "stick" and meta["methods"] == list(METHODS)
    assert summary["name"] == "synthetic"
    with open(path, "rb") as fh:
        records = [r for r in make_reader(fh).iter_metadata() if r.name == "dsmc.track"]
    assert len(records) == 1 and records[0].metadata["schema_version"] == "1"


def test_messages_counts_and_times(written):
    track, path = written
    msgs = _messages(path)
    want = _expected_topics()
    assert {k: (v[0][1], len(v)) for k, v in msgs.items()} == want
    for topic, items in msgs.items():
        times = [t for t, *_ in items]
        assert all(b > a for a, b in zip(times, times[1:], strict=False)), topic
    expect_ns = [round(t * 1e9) for t in track["methods"]["dsmc"]["body_times"].tolist()]
    assert [t for t, *_ in msgs["/tf"]] == expect_ns
    assert msgs["/paths"][0][0] == expect_ns[0]  # the earliest time in the track
    for src in (*METHODS, "captured"):
        for s in SIDES:
            items = msgs[f"/{src}/{s}/end_point"]
            src_path = (track["captured"] if src == "captured" else track["methods"][src]["paths"])[s]
            got = np.array([[d["pose"]["position"][a] for a in "xyz"] for *_, d in items])
            np.testing.assert_array_equal(got, src_path["points"])
            for t, _, d in items:
                assert d["frame_id"] == "world" and _ns(d["timestamp"]) == t
                assert d["pose"]["orientation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def test_tf_frames_and_quaternions(written):
    track, path = written
    tf = _messages(path)["/tf"]
    frames = {f"{m}/{b}" for m in METHODS for b in BODIES}
    for i, (t, _, d) in enumerate(tf):
        assert {x["child_frame_id"] for x in d["transforms"]} == frames
        assert len(d["transforms"]) == len(frames)
        for x in d["transforms"]:
            assert x["parent_frame_id"] == "world" and _ns(x["timestamp"]) == t
            q = np.array([x["rotation"][a] for a in "xyzw"])
            assert abs(np.linalg.norm(q) - 1.0) < 2e-7  # normalised, then rounded to float32
            assert np.array_equal(q, _f32(q))
            m, b = x["child_frame_id"].split("/")
            pose = track["methods"][m]["body_poses"][i, BODIES.index(b)]
            np.testing.assert_array_equal([x["translation"][a] for a in "xyz"], _f32(pose[:3]))
            np.testing.assert_allclose(q, pose[3:], rtol=0, atol=6e-8)  # half a float32 step at 1


def test_scene_update_lines_and_spheres(written):
    track, path = written
    (_, _, scene), = _messages(path)["/paths"]
    assert scene["deletions"] == []
    ents = {e["id"]: e for e in scene["entities"]}
    want_lines = {f"captured/{s}": track["captured"][s] for s in SIDES}
    want_lines |= {f"{m}/{s}": track["methods"][m]["paths"][s] for m in METHODS for s in SIDES}
    assert set(ents) == set(want_lines) | {f"targets/{s}" for s in SIDES}
    colors = {}
    for eid, src in want_lines.items():
        e = ents[eid]
        assert e["frame_id"] == "world" and e["frame_locked"] is False
        assert e["lifetime"] == {"sec": 0, "nsec": 0} and e["spheres"] == []
        (line,) = e["lines"]
        assert line["type"] == 0 and line["scale_invariant"] is False and line["thickness"] > 0
        got = np.array([[p[a] for a in "xyz"] for p in line["points"]])
        np.testing.assert_array_equal(got, src["points"])
        colors[eid] = tuple(line["color"][c] for c in "rgba")
    # one colour for the captured paths, one per method, all different
    for s in SIDES:
        assert colors[f"captured/{s}"] == colors["captured/left"]
        assert colors[f"dsmc/{s}"] == colors["dsmc/left"] and colors[f"jacobian/{s}"] == colors["jacobian/left"]
    assert len({colors["captured/left"], colors["dsmc/left"], colors["jacobian/left"]}) == 3
    for s in SIDES:
        e = ents[f"targets/{s}"]
        assert e["lines"] == [] and len(e["spheres"]) == N_TARGETS
        got = np.array([[sp["pose"]["position"][a] for a in "xyz"] for sp in e["spheres"]])
        np.testing.assert_array_equal(got, track["targets"][s]["points"])
        assert all(sp["size"]["x"] > 0 for sp in e["spheres"])
        meta = {kv["key"]: kv["value"] for kv in e["metadata"]}
        assert json.loads(meta["times"]) == track["targets"][s]["times"].tolist()


def _nan_at(a, idx):
    a = np.array(a, dtype=float)
    a[idx] = np.nan
    return a


def _poses(r: TrackRecord, m: str):
    return r.methods[m].body_poses


BAD = [  # a record that cannot be made (checked when made), or one that MCAP cannot hold (checked on write)
    (lambda r: _with_method(r, "dsmc", body_poses=_nan_at(_poses(r, "dsmc"), (3, 1, 0))),
     r"methods\.dsmc\.body_poses.*non-finite"),
    (lambda r: _with_method(r, "dsmc", body_poses=_poses(r, "dsmc")[:, :2]), r"methods\.dsmc\.body_poses.*shape"),
    (lambda r: _with_method(r, "dsmc", body_poses=_poses(r, "dsmc") * 2.0), r"methods\.dsmc\.body_poses.*norm"),
    (lambda r: _with_method(r, "jacobian", body_times=r.methods["jacobian"].body_times[:-1]),
     r"methods\.jacobian\.body_poses.*shape"),
    (lambda r: _with_method(r, "jacobian", body_times=r.methods["jacobian"].body_times[::-1].copy()),
     r"methods\.jacobian\.body_times.*increase"),
    (lambda r: _with_method(r, "jacobian", bodies=("a", "a", "b")), r"methods\.jacobian\.bodies.*repeated"),
    (lambda r: _with_method(r, "dsmc", end_points={**r.methods["dsmc"].end_points,
                                                   "left": r.methods["dsmc"].end_points["left"][:-1]}),
     r"methods\.dsmc\.end_points\.left.*shape"),
    (lambda r: dataclasses.replace(r, captured={**r.captured, "up": r.captured["left"]}), r"captured.*side"),
    (lambda r: dataclasses.replace(r, captured={**r.captured, "right": [(_nan_at(r.captured["right"][0][0], 5),
                                                                         r.captured["right"][0][1])]}),
     r"captured\.right\.0\.times.*non-finite"),
    (lambda r: dataclasses.replace(r, captured={**r.captured, "right": [(r.captured["right"][0][0],
                                                                         r.captured["right"][0][1][:, :2])]}),
     r"captured\.right\.0\.points.*shape"),
    (lambda r: dataclasses.replace(r, captured={**r.captured, "left": [(r.captured["left"][0][0] - 1.0,
                                                                        r.captured["left"][0][1])]}),
     r"captured\.left\.times.*\[0, 2\*\*32\)"),
    (lambda r: dataclasses.replace(r, targets={**r.targets, "left": [(r.targets["left"][0][0],
                                                                      r.targets["left"][0][1][:-1])]}),
     r"targets\.left\.0\.points.*shape"),
    (lambda r: dataclasses.replace(r, targets={"left": r.targets["left"]}), r"targets: sides"),
    (lambda r: dataclasses.replace(r, methods={"captured": r.methods["dsmc"]}), r"method name 'captured'"),
    (lambda r: dataclasses.replace(r, methods={"targets": r.methods["dsmc"]}), r"method name 'targets'"),
    (lambda r: dataclasses.replace(r, methods={"a/b": r.methods["dsmc"]}), r"method name 'a/b'"),
    (lambda r: dataclasses.replace(r, methods={}), r"methods: none"),
]


@pytest.mark.parametrize(("change", "match"), BAD, ids=[m for _, m in BAD])
def test_bad_input_raises_and_writes_nothing(tmp_path, change, match):
    path = tmp_path / "bad.mcap"
    with pytest.raises(ValueError, match=match):
        write_track_mcap(path, change(_track()))
    assert list(tmp_path.iterdir()) == []


def test_failed_write_keeps_previous_file(tmp_path, monkeypatch):
    from pipeline.export import foxglove as fmt

    path = write_track_mcap(tmp_path / "t.mcap", _track(seed=1))
    before = path.read_bytes()

    def boom(*_a, **_k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(fmt, "_scene_update", boom)  # fails half-way through writing the file
    with pytest.raises(RuntimeError, match="disk full"):
        write_track_mcap(path, _track(seed=2))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["t.mcap"]
    with pytest.raises(ValueError):
        write_track_mcap(path, _with_method(_track(), "dsmc", body_poses=_poses(_track(), "dsmc") * 2.0))
    assert path.read_bytes() == before


def test_one_arm(tmp_path):
    # A one-arm capture: only its side is written, for every method.
    r = _track()
    r = dataclasses.replace(r, captured={"left": r.captured["left"]}, targets={"left": r.targets["left"]})
    summary = read_track_mcap_summary(write_track_mcap(tmp_path / "t.mcap", r))
    assert "/jacobian/right/end_point" not in summary["topics"] and "/dsmc/right/end_point" not in summary["topics"]
    assert "/captured/right/end_point" not in summary["topics"]
    assert summary["topics"]["/dsmc/left/end_point"] == S and summary["topics"]["/tf"] == S
    (_, _, scene), = _messages(tmp_path / "t.mcap")["/paths"]
    ents = {e["id"]: e for e in scene["entities"]}
    assert len(ents["targets/left"]["spheres"]) == N_TARGETS and "targets/right" not in ents


def test_channel_schemas_are_the_official_foxglove_ones(written):
    """Each schema is the official type's FileDescriptorSet, and each message is that type and nothing more."""
    _, path = written
    want = {name: build_file_descriptor_set(cls).SerializeToString() for name, cls in FOXGLOVE_TYPES.items()}
    with open(path, "rb") as fh:
        for schema, channel, msg in make_reader(fh).iter_messages():
            assert schema.data == want[schema.name], channel.topic
            # re-encoded by the official class, byte for byte: no field it does not know
            assert FOXGLOVE_TYPES[schema.name].FromString(msg.data).SerializeToString() == msg.data, channel.topic


def test_messages_parse_as_foxglove_protobuf(written):
    """Every message parses with Foxglove's own classes (foxglove-schemas-protobuf)."""
    _, path = written
    parsed = defaultdict(list)
    with open(path, "rb") as fh:
        for schema, _, msg in make_reader(fh).iter_messages():
            parsed[schema.name].append(FOXGLOVE_TYPES[schema.name].FromString(msg.data))
    assert {k: len(v) for k, v in parsed.items()} == {
        "foxglove.FrameTransforms": S, "foxglove.PoseInFrame": 6 * S, "foxglove.SceneUpdate": 1,
    }
    (scene,) = parsed["foxglove.SceneUpdate"]
    line = scene.entities[0].lines[0]
    assert line.type == 0 and not line.scale_invariant and len(line.points) == S
    assert scene.entities[0].lifetime.ToNanoseconds() == 0
    assert scene.entities[0].timestamp.ToNanoseconds() == 250_000_000
    assert parsed["foxglove.FrameTransforms"][0].transforms[0].timestamp.ToNanoseconds() == 250_000_000


def test_methods_on_different_timelines_share_tf(tmp_path):
    r = _track()
    jac = r.methods["jacobian"]
    r = _with_method(r, "jacobian", body_times=jac.body_times[::2] + 0.005,  # between the dsmc samples
                     body_poses=jac.body_poses[::2])
    path = write_track_mcap(tmp_path / "t.mcap", r)
    tf = _messages(path)["/tf"]
    assert len(tf) == S + S // 2
    times = [t for t, *_ in tf]
    assert times == sorted(times) and len(set(times)) == len(times)
    for _, _, d in tf:
        methods = {x["child_frame_id"].split("/")[0] for x in d["transforms"]}
        assert len(methods) == 1 and len(d["transforms"]) == len(BODIES)
