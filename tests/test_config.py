"""Config loading: defaults, YAML files, --set overrides, and errors that name the key and file."""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import pytest
import yaml

from pipeline.cli import resolve_config
from pipeline.config import (
    SECTIONS,
    Config,
    IngestConfig,
    Section,
    describe,
    load_config,
    parse_override,
)
from pipeline.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ROOT / "configs" / "default.yaml"


def _nested(cls: type) -> dict[str, type | None]:
    """Each key of a section: its section class where it is a nested section, else None."""
    hints = typing.get_type_hints(cls)
    return {f.name: (hints[f.name] if isinstance(hints[f.name], type) and issubclass(hints[f.name], Section) else None)
            for f in dataclasses.fields(cls)}


def _keys(cls: type) -> dict:
    """Every key of a section, nested sections as dicts of their own keys."""
    return {k: (_keys(sub) if sub else None) for k, sub in _nested(cls).items()}


def test_default_yaml_is_generated_from_the_declarations():
    # configs/default.yaml is `dsmc config --doc`: regenerate it with `dsmc config --doc > configs/default.yaml`.
    assert DEFAULT.read_text() == describe()
    assert load_config(DEFAULT) == Config()
    data = yaml.safe_load(DEFAULT.read_text())
    assert set(data) == set(SECTIONS)

    def shape(d):
        return {k: (shape(v) if isinstance(v, dict) and k not in ("mapping",) else None) for k, v in d.items()}

    for name, cls in SECTIONS.items():
        assert shape(data[name]) == _keys(cls), name


def test_every_key_declares_a_doc_and_its_type():
    def walk(cls):
        for f in dataclasses.fields(cls):
            assert f.metadata.get("doc"), f"{cls.__name__}.{f.name} has no doc"
            if _nested(cls)[f.name]:
                walk(_nested(cls)[f.name])

    for cls in SECTIONS.values():
        walk(cls)
    text = describe()
    assert "ingest:" in text and "drop_tpose" in text and "    v_max: 6.0  #" in text


def test_overrides_parse_yaml_values():
    cfg = load_config(DEFAULT, ["ingest.units=cm", "ingest.rate_hz=120", "ingest.require_landmarks=false"])
    assert cfg.ingest.units == "cm"
    assert cfg.ingest.rate_hz == 120.0 and isinstance(cfg.ingest.rate_hz, float)
    assert cfg.ingest.require_landmarks is False
    cfg = load_config(None, ["ingest.mcap_topics=[/tf, /pose]", "landmarks.mapping={right_wrist: RWRI}"])
    assert cfg.ingest.mcap_topics == ("/tf", "/pose")
    assert cfg.landmarks.mapping == {"right_wrist": "RWRI"}


def test_unknown_key_names_key_file_and_valid_keys(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("ingest:\n  unit: cm\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert str(p) in msg and "ingest.unit" in msg and "units" in msg and "drop_tpose" in msg


def test_unknown_section(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("injest:\n  units: cm\n")
    with pytest.raises(ConfigError, match="unknown section 'injest'.*ingest"):
        load_config(p)


@pytest.mark.parametrize(
    "override",
    ["ingest.units=furlong", "ingest.rate_hz=fast", "ingest.require_landmarks=3", "ingest.c3d_timeout_s=true",
     "ingest.mcap_topics=/tf", "ingest.max_memory_mb=1.5"],
)
def test_wrong_types_are_errors(override):
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    assert override.split("=")[0] in str(e.value) and "--set" in str(e.value)


def test_bad_override_syntax():
    for bad in ["ingest", "ingest.units", "units=cm", "a.b.c=1"]:
        with pytest.raises(ConfigError):
            load_config(None, [bad])
    assert parse_override("ingest.units= cm") == (("ingest", "units"), "cm")
    assert parse_override("track.tracking.v_max=5") == (("track", "tracking", "v_max"), 5)


def test_invalid_yaml_and_missing_file(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("ingest: [unclosed\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(p)
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "absent.yaml")
    p.write_text("- just a list\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(p)


def test_landmark_preset_checked_at_load():
    with pytest.raises(ConfigError, match="^--set landmarks.preset=nope: landmarks.preset: unknown preset"):
        resolve_config(None, ["landmarks.preset=nope"])
    with pytest.raises(ConfigError, match="unknown landmark"):
        load_config(None, ["landmarks.mapping={right_pinky: X}"])  # right_thumb is a landmark now


def test_digest_is_stable_and_sensitive():
    a, b = load_config(DEFAULT), load_config(None)
    assert a.digest() == b.digest()
    assert load_config(None, ["ingest.units=cm"]).digest() != a.digest()
    assert IngestConfig() == a.ingest


BAD_VALUES = [
    "ingest.rate_hz=0", "ingest.rate_hz=-5", "ingest.c3d_timeout_s=0", "ingest.max_memory_mb=1",
    "character.height_m=0.1", "track.dt=0", "track.dt=-0.001", "track.dt=0.02", "track.dt=.nan",
    "track.kin_every=0", "track.reach.bandwidth_hz=0", "track.reach.bandwidth_hz=600", "track.reach.v_max=0",
    "track.reach.v_max=.inf",
    "track.tracking.bandwidth_hz=-1", "track.tracking.v_max=0", "track.tracking.eta_max=0",
    "track.tracking.leash=-1", "track.tracking.lead_s=-0.1", "track.tracking.via_radius_rel=0",
    "track.tracking.via_radius_rel=1",
    "track.reach.success_tol=0", "track.pid.reference_weight=2", "track.tracking.min_time_to_go_s=0",
    "track.max_joint_velocity=0", "track.reach.time_limit_s=0", "track.reach.eta_max=0", "track.reach.leash=0",
    "track.loop=open", "track.plan.iters=0", "track.plan.tol_rel=0", "track.plan.posture_k=-0.1",
    "track.plan.cutoff_hz=-1", "track.plan.cutoff_hz=.nan", "track.jacobian.dls_lambda=-1", "track.dsmc.search_eps=-1",
    "learn.samples=0", "learn.seed=-1", "learn.step_rad=0", "learn.n_neighbors=0",
    "learn.eps_sensory_deg=180", "learn.taper=-1",
    "retarget.reach_fraction=0", "retarget.reach_fraction=1.01", "retarget.max_gap_s=-0.1",
    "retarget.min_segment_s=-1", "landmarks.spike_speed_mps=0", "landmarks.freeze_s=0",
    "subsample.tolerance_rel=0", "subsample.tolerance_rel=1", "subsample.tolerance_rel=-0.01",
    "subsample.lowpass_hz=-1", "subsample.lowpass_order=0", "subsample.max_segment_s=0",
    "subsample.max_segment_s=1e9",
    "run.record_hz=0", "run.record_hz=5000", "run.body_hz=-1", "run.max_duration_s=0", "run.methods=[]",
    "run.methods=[dsmc, dsmc]", "run.methods=[pid]", "run.time_limit_factor=0", "run.time_limit_base_s=-1",
    "video.fps=0", "video.width=161", "video.height=10", "video.fov_deg=500", "video.formats=[avi]",
]


@pytest.mark.parametrize("override", BAD_VALUES)
def test_out_of_range_values_are_one_line_errors_naming_the_key(override):
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    key = override.split("=")[0]
    msg = str(e.value)
    assert msg.startswith(f"--set {override}: {key}: ") and "\n" not in msg and "got" in msg


def test_range_errors_name_the_config_file(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("subsample:\n  tolerance_rel: -0.5\n")
    with pytest.raises(ConfigError, match=rf"^{p}: subsample.tolerance_rel: must be in \(0, 1\)"):
        load_config(p)


def test_the_defaults_and_edge_values_are_accepted():
    Config()
    cfg = load_config(None, ["retarget.reach_fraction=1", "retarget.max_gap_s=0", "subsample.lowpass_hz=0",
                             "track.dt=0.01", "run.record_hz=100", "track.kin_every=1", "run.max_duration_s=null",
                             "ingest.rate_hz=null", "track.tracking.lead_s=0"])
    assert cfg.track.dt == 0.01 and cfg.track.tracking.lead_s == 0.0


def test_a_config_built_in_code_is_checked_when_made():
    with pytest.raises(ConfigError, match=r"^config: track.dt: must be in \(0, 0.01\]"):
        dataclasses.replace(Config().track, dt=0.0)
    with pytest.raises(ConfigError, match=r"^config: track.tracking.v_max: must be in \(0, 100\] m/s, got -1.0"):
        dataclasses.replace(Config().track.tracking, v_max=-1)
    with pytest.raises(ConfigError, match=r"^config: learn.samples: expected int, got 1.5"):
        dataclasses.replace(Config().learn, samples=1.5)
    # Cross-key rules: a rate beyond the physics rate.
    with pytest.raises(ConfigError, match=r"^config: run.record_hz: must be in \(0, 100\] Hz"):
        Config(track=dataclasses.replace(Config().track, dt=0.01), run=dataclasses.replace(Config().run, record_hz=200.0))


@pytest.mark.parametrize("old, new", [
    ("track.tracking_v_max=5", "track.tracking.v_max"), ("track.bandwidth_hz=5", "track.reach.bandwidth_hz"),
    ("track.plan_iters=5", "track.plan.iters"), ("track.dsmc_search_eps=0", "track.dsmc.search_eps"),
    ("track.gravity_compensation=false", "track.pid.gravity_compensation"),
    ("track.dsmc_gain=map", "experiment.dsmc_gain"),
])
def test_an_old_key_name_names_the_new_one(old, new):
    with pytest.raises(ConfigError) as e:
        load_config(None, [old])
    assert str(e.value) == f"--set {old}: {old.split('=')[0]} is now {new}"


def test_a_removed_key_says_why(tmp_path):
    p = tmp_path / "old.yaml"
    p.write_text("learn:\n  batch: 64\n")
    with pytest.raises(ConfigError, match=rf"^{p}: learn.batch was removed: "):
        load_config(p)


def test_nested_sections_merge_key_by_key(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("track:\n  tracking:\n    v_max: 4\n  plan:\n    iters: 3\n")
    cfg = load_config(p, ["track.tracking.leash=0.5"])
    assert cfg.track.tracking.v_max == 4.0 and cfg.track.tracking.leash == 0.5 and cfg.track.plan.iters == 3
    assert cfg.track.tracking.eta_max == Config().track.tracking.eta_max
    with pytest.raises(ConfigError, match=rf"^{p}: unknown key track.tracking.vmax; valid keys in \[track.tracking\]"):
        p.write_text("track:\n  tracking:\n    vmax: 4\n")
        load_config(p)
    with pytest.raises(ConfigError, match="track.plan must be a mapping"):
        load_config(None, ["track.plan=3"])
