"""Config loading: defaults, YAML files, --set overrides, and errors that name the key and file."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from pipeline.config import (
    SECTIONS,
    Config,
    IngestConfig,
    check_config,
    describe,
    field_docs,
    load_config,
    parse_override,
)
from pipeline.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ROOT / "configs" / "default.yaml"


def test_default_yaml_equals_builtin_defaults():
    # The shipped file must say what the code does when it is absent (installed package).
    assert load_config(DEFAULT) == Config()
    data = yaml.safe_load(DEFAULT.read_text())
    assert set(data) == set(SECTIONS)
    for name, cls in SECTIONS.items():
        assert set(data[name]) == {f.name for f in dataclasses.fields(cls)}, name


def test_every_field_has_a_docstring():
    for cls in SECTIONS.values():
        docs = field_docs(cls)
        for f in dataclasses.fields(cls):
            assert docs.get(f.name), f"{cls.__name__}.{f.name} has no docstring"
    text = describe()
    assert "ingest:" in text and "drop_tpose" in text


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
    assert parse_override("ingest.units= cm") == ("ingest", "units", "cm")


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
    with pytest.raises(ConfigError, match="unknown preset"):
        load_config(None, ["landmarks.preset=nope"])
    with pytest.raises(ConfigError, match="unknown landmark"):
        load_config(None, ["landmarks.mapping={right_thumb: X}"])


def test_digest_is_stable_and_sensitive():
    a, b = load_config(DEFAULT), load_config(None)
    assert a.digest() == b.digest()
    assert load_config(None, ["ingest.units=cm"]).digest() != a.digest()
    assert IngestConfig() == a.ingest


BAD_VALUES = [
    "ingest.rate_hz=0", "ingest.rate_hz=-5", "ingest.c3d_timeout_s=0", "ingest.max_memory_mb=1",
    "character.height_m=0.1", "track.dt=0", "track.dt=-0.001", "track.dt=0.02", "track.dt=.nan",
    "track.kin_every=0", "track.bandwidth_hz=0", "track.bandwidth_hz=600", "track.v_max=0", "track.v_max=.inf",
    "track.tracking_bandwidth_hz=-1", "track.tracking_v_max=0", "track.tracking_eta_max=0",
    "track.tracking_leash=-1", "track.tracking_lead_s=-0.1", "track.via_radius_rel=0", "track.via_radius_rel=1",
    "track.success_tol=0", "track.reference_weight=2", "track.min_time_to_go_s=0", "track.max_joint_velocity=0",
    "track.time_limit_s=0", "track.eta_max=0", "track.leash=0",
    "track.loop=open", "track.plan_iters=0", "track.plan_tol_rel=0", "track.plan_posture_k=-0.1",
    "track.plan_cutoff_hz=-1", "track.plan_cutoff_hz=.nan",
    "learn.samples=0", "learn.seed=-1", "learn.step_rad=0", "learn.n_neighbors=0", "learn.batch=0",
    "learn.eps_sensory_deg=180", "learn.taper=-1",
    "retarget.reach_fraction=0", "retarget.reach_fraction=1.01", "retarget.max_gap_s=-0.1",
    "retarget.min_segment_s=-1", "retarget.spike_speed_mps=0", "retarget.freeze_s=0",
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


def test_check_config_accepts_the_defaults_and_edge_values():
    check_config(Config())
    cfg = load_config(None, ["retarget.reach_fraction=1", "retarget.max_gap_s=0", "subsample.lowpass_hz=0",
                             "track.dt=0.01", "run.record_hz=100", "track.kin_every=1", "run.max_duration_s=null",
                             "ingest.rate_hz=null", "track.tracking_lead_s=0"])
    check_config(cfg)


def test_check_config_catches_a_config_built_in_code():
    bad = dataclasses.replace(Config(), track=dataclasses.replace(Config().track, dt=0.0))
    with pytest.raises(ConfigError, match=r"^config: track.dt: must be in \(0, 0.01\]"):
        check_config(bad)
