"""Stage 4 (learn): the naive and active learners on the real DART character, the model cache, dsmc learn."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from dsmc_testutil import ROOT

from pipeline import learn
from pipeline.config import LearnConfig
from pipeline.errors import ConfigError, SchemaError
from pipeline.grnn import GRNNRegressor
from pipeline.learn import (
    default_models_dir,
    learn_map,
    load_or_learn,
    map_quality,
    model_key,
    model_path,
)
from pipeline.sim.character import Character
from pipeline.sim.dsmc import MIRROR, mirror_direction

LEARNERS = ("naive", "active")


@pytest.fixture(scope="module")
def learned(paper):
    """``learned(learner, samples, **settings)`` -> (model, stats), learned once per module."""
    memo: dict = {}

    def get(learner: str, samples: int, chunk_max: int = learn.CHUNK_MAX, **kw):
        key = (learner, samples, chunk_max, tuple(sorted(kw.items())))
        if key not in memo:
            memo[key] = learn_map(paper, LearnConfig(learner=learner, samples=samples, **kw), chunk_max=chunk_max)
        return memo[key]

    return get


def _fk_dir(c: Character, side: str, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    ds = c.fk(side, q + dq) - c.fk(side, q)
    return ds / np.linalg.norm(ds)


# -- the learners ------------------------------------------------------------------------------


@pytest.mark.parametrize("learner", LEARNERS)
def test_deterministic_for_a_seed(learner, paper, learned):
    m1, s1 = learned(learner, 1500)
    m2, s2 = learn_map(paper, LearnConfig(learner=learner, samples=1500))
    assert m1.n_samples_ == m2.n_samples_ == 1500 and s1["candidates"] == s2["candidates"]
    assert np.array_equal(m1.X_, m2.X_) and np.array_equal(m1.Y_, m2.Y_) and np.array_equal(m1.G_, m2.G_)
    m3, _ = learned(learner, 1500, seed=1)
    assert not np.array_equal(m1.X_[:100], m3.X_[:100])


@pytest.mark.parametrize("learner", LEARNERS)
def test_chunked_learning_equals_one_candidate_at_a_time(learner, learned):
    # chunk_max=1 tests every candidate against the map as it stands (the algorithm as written in dsmc.md §4);
    # the default chunks answer hundreds at once and recompute those a newer sample changed.
    seq, s_seq = learned(learner, 400, chunk_max=1)
    chunked, s_ch = learned(learner, 400)
    assert s_seq["recomputed"] == 0 and s_ch["recomputed"] > 0
    assert s_seq["candidates"] == s_ch["candidates"]
    assert np.array_equal(seq.X_, chunked.X_) and np.array_equal(seq.Y_, chunked.Y_)


@pytest.mark.parametrize("learner", LEARNERS)
def test_samples_are_in_the_limits_unit_and_match_the_kinematics(learner, paper, learned):
    model, stats = learned(learner, 1500)
    arm = paper.arm("right")
    n = arm.n
    assert model.n_state_ == n and model.n_features_in_ == n + 3 and model.n_outputs_ == n
    Q = model.X_[:, :n]
    assert np.all(Q >= arm.lower) and np.all(Q <= arm.upper)
    assert np.allclose(np.linalg.norm(model.X_[:, n:], axis=1), 1.0, atol=1e-12)
    assert np.allclose(np.linalg.norm(model.Y_, axis=1), 1.0, atol=1e-12)
    # |J u| <= sum_j |J_j| |u_j| <= L |u|_1 <= L sqrt(n): each column's lever arm is at most the arm length.
    assert np.all(model.G_ > 0) and np.all(model.G_ < arm.length * math.sqrt(n))
    # The stored direction is what exact FK gives for the stored (unclipped) step, and G its gain.
    r = LearnConfig().step_rad
    for i in range(0, 1500, 97):
        q, u = Q[i], model.Y_[i]
        if np.any(q + r * u > arm.upper) or np.any(q + r * u < arm.lower):
            continue
        ds = paper.fk("right", q + r * u) - paper.fk("right", q)
        assert np.allclose(ds / np.linalg.norm(ds), model.X_[i, n:], atol=1e-9)
        assert np.linalg.norm(ds) / r == pytest.approx(model.G_[i], rel=1e-9)
    assert stats["samples"] == 1500 and not stats["stopped_early"] and stats["warnings"] == []
    assert stats["acceptance"] == pytest.approx(1500 / stats["candidates"])
    assert stats["acceptance_trace"][-1][0] == 1500 and len(stats["acceptance_trace"]) == 10
    assert 100 < stats["bytes_per_sample"] < 400


@pytest.mark.parametrize("learner", LEARNERS)
def test_the_first_k_samples_are_always_stored(learner, learned):
    K = LearnConfig().n_neighbors
    first, s = learned(learner, K)
    assert s["candidates"] == K and s["acceptance"] == 1.0
    model, _ = learned(learner, 1500)
    assert np.array_equal(model.X_[:K], first.X_)


@pytest.mark.parametrize("learner", LEARNERS)
def test_each_stored_sample_failed_the_novelty_test_of_the_map_before_it(learner, paper, learned):
    cfg = LearnConfig(learner=learner, samples=1500)
    model, _ = learned(learner, 1500)
    arm, n, p = paper.arm("right"), paper.arm("right").n, cfg.samples
    for i in (40, 41, 200, 777, 1499):
        before = GRNNRegressor(n_neighbors=cfg.n_neighbors, n_state=n).fit(model.X_[:i], model.Y_[:i], model.G_[:i])
        x, u = model.X_[i], model.Y_[i]
        uhat = before.predict(x[None])[0]
        if learner == "naive":
            eps = max(cfg.eps_min, cfg.eps_start * math.sqrt(1 - i / p))
            assert np.linalg.norm(uhat - u) > eps
        else:
            q1 = np.clip(x[:n] + cfg.step_rad * uhat, arm.lower, arm.upper)
            d = paper.fk("right", q1) - paper.fk("right", x[:n])
            angle = math.degrees(math.acos(np.clip(d @ x[n:] / np.linalg.norm(d), -1, 1)))
            assert angle > cfg.eps_sensory_deg


def test_batched_answers_are_the_maps_predictions(learned):
    model, _ = learned("active", 1500)
    rng = np.random.default_rng(5)
    X = model.X_[rng.integers(0, 1500, 300)].copy()
    X[:, :6] += rng.normal(0, 0.05, (300, 6))
    pred, r2 = model.predict_scaled(X * model.scale_)  # the learners' query
    assert np.array_equal(pred.y, model.predict(X))
    dist, _ = model.kneighbors(X)
    assert np.allclose(np.sqrt(r2), dist[:, -1], rtol=1e-12)


def test_map_quality_improves_with_p_and_active_beats_naive(learned):
    small = learned("active", 500)[1]["quality"]
    big = learned("active", 4000)[1]["quality"]
    naive = learned("naive", 4000)[1]["quality"]
    assert small["median_deg"] > big["median_deg"] + 5.0
    assert small["p90_deg"] > big["p90_deg"]
    # At equal memory the sensory-space test stores where the map is still wrong (dsmc.md §4.2 A).
    assert naive["median_deg"] > big["median_deg"] + 3.0 and naive["p90_deg"] > big["p90_deg"]
    assert big["frac_over_90"] < 0.01 and big["pairs"] == learn.QUALITY_PAIRS  # dsmc.md §6.4: < 1% backwards


def test_active_gives_up_with_a_warning_when_acceptance_is_too_rare(paper):
    cfg = LearnConfig(learner="active", samples=200, eps_sensory_deg=179.0, max_candidates_factor=2)
    model, stats = learn_map(paper, cfg)
    assert stats["stopped_early"] and stats["candidates"] == 400 and model.n_samples_ == stats["samples"] < 200
    assert "max_candidates_factor" in stats["warnings"][0]


def test_bad_settings_are_one_line_config_errors(paper):
    with pytest.raises(ConfigError, match="learn.samples"):
        LearnConfig(samples=0)
    with pytest.raises(ConfigError, match="learn.eps_sensory_deg"):
        LearnConfig(eps_sensory_deg=0.0)


def test_learning_leaves_the_characters_state_alone(paper):
    paper.set_arm_positions("right", paper.arm("right").upper)
    q = paper.positions()
    try:
        learn_map(paper, LearnConfig(samples=50))
        assert np.array_equal(paper.positions(), q)
    finally:
        paper.reset()


# -- mirroring ------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["paper", "default"])
def test_left_and_right_arms_are_mirror_images(which, request):
    c = request.getfixturevalue(which)
    left, right = c.arm("left"), c.arm("right")
    assert np.array_equal(left.lower, right.lower) and np.array_equal(left.upper, right.upper)
    Q = np.random.default_rng(3).uniform(right.lower, right.upper, (500, right.n))
    # The same joint angles put the two hands at mirrored points, so the same joint step moves them
    # along mirrored directions: a map learned on the right arm serves the left with d -> diag(1,-1,1) d.
    assert np.abs(c.fk_many("left", Q) - MIRROR * c.fk_many("right", Q)).max() < 1e-12
    for q in Q[:5]:
        c.set_arm_positions("left", q)
        c.set_arm_positions("right", q)
        assert np.abs(c.jacobian("left") - MIRROR[:, None] * c.jacobian("right")).max() < 1e-12
    c.reset()


def test_a_right_arm_map_serves_the_left_arm_mirrored(paper, learned):
    model, _ = learned("active", 1500)
    arm = paper.arm("right")
    rng = np.random.default_rng(11)
    q = rng.uniform(arm.lower, arm.upper, (200, arm.n))
    d_left = rng.normal(size=(200, 3))
    d_left /= np.linalg.norm(d_left, axis=1, keepdims=True)
    # The left arm asks the right arm's map with its goal mirrored, and steps its own joints along the answer.
    u = model.predict(np.hstack([q, mirror_direction("left", "right", d_left)]))
    moved = paper.fk_many("left", q + 1e-3 * u) - paper.fk_many("left", q)
    cos_left = np.einsum("ij,ij->i", moved, d_left) / np.linalg.norm(moved, axis=1)
    moved_r = paper.fk_many("right", q + 1e-3 * u) - paper.fk_many("right", q)
    cos_right = np.einsum("ij,ij->i", moved_r, d_left * MIRROR) / np.linalg.norm(moved_r, axis=1)
    assert np.abs(cos_left - cos_right).max() < 1e-9  # the same quality, pair for pair
    right = map_quality(model, paper, "right")
    left = map_quality(model, paper, "left", map_side="right")
    assert left["median_deg"] == pytest.approx(right["median_deg"], abs=1.5)  # other pairs, same distribution
    unmirrored = map_quality(model, paper, "left", map_side="left")  # the wrong way round
    assert unmirrored["median_deg"] > right["median_deg"] + 20.0


def test_mirror_direction():
    d = np.array([[0.1, 0.2, 0.3], [1.0, -1.0, 0.0]])
    assert np.array_equal(mirror_direction("left", "right", d), d * [1, -1, 1])
    assert np.array_equal(mirror_direction("right", "right", d), d)
    assert mirror_direction("right", "left", np.array([0.0, 1.0, 0.0])).tolist() == [0.0, -1.0, 0.0]
    with pytest.raises(ValueError, match="side"):
        mirror_direction("up", "left", d)


# -- the model cache --------------------------------------------------------------------------


def test_cache_reuses_the_map_and_keeps_the_stats(paper, tmp_path):
    cfg = LearnConfig(samples=300)
    m1, info1 = load_or_learn(paper, cfg, tmp_path)
    path = Path(info1["path"])
    assert not info1["cached"] and path.is_file() and path.parent == tmp_path
    assert path.name == f"paper6dof-{cfg.learner}-p300-s0-{model_key(paper, cfg)}.npz"
    side = json.loads(path.with_suffix(".json").read_text())
    assert side["stats"] == info1["stats"] and side["key"] == info1["key"] and side["character"] == "paper6dof"
    assert side["stats"]["samples"] == 300 and "median_deg" in side["stats"]["quality"]
    m2, info2 = load_or_learn(paper, cfg, tmp_path)
    assert info2["cached"] and info2["learn_seconds"] == 0.0 and info2["path"] == info1["path"]
    assert info2["original_learn_seconds"] == info1["learn_seconds"] and info2["stats"] == info1["stats"]
    Xq = np.hstack([m1.X_[:50, :6] + 0.01, m1.X_[:50, 6:]])
    assert np.array_equal(m1.predict(Xq), m2.predict(Xq))
    path.with_suffix(".json").unlink()  # a lost sidecar is written again from the model's own header
    assert load_or_learn(paper, cfg, tmp_path)[1]["cached"]
    assert json.loads(path.with_suffix(".json").read_text())["stats"] == info1["stats"]
    _, info3 = load_or_learn(paper, cfg, tmp_path, force=True)
    assert not info3["cached"]


def test_every_setting_that_changes_the_map_changes_the_key(paper, default):
    base = LearnConfig(samples=300, learner="naive")
    k0 = model_key(paper, base)
    assert len(k0) == 16 and int(k0, 16) >= 0 and model_key(paper, base) == k0
    changed = [{"seed": 1}, {"samples": 301}, {"learner": "active"}, {"eps_min": 0.2}, {"side": "left"},
               {"min_acceptance": 0.02}]
    keys = {model_key(paper, dataclasses.replace(base, **c)) for c in changed}
    assert len(keys) == len(changed) and k0 not in keys
    assert model_key(default, base) != k0
    assert model_key(Character.load("paper6dof", height_m=1.6), base) != k0


def test_the_code_version_of_the_map_sources_is_in_the_key(paper, monkeypatch):
    # tests/test_provenance.py edits a copy of the package for real; here: the key follows that hash alone.
    from pipeline.provenance import PACKAGE_DIR

    assert all((PACKAGE_DIR / part).exists() for part in learn.MAP_SOURCES)
    k0 = model_key(paper, LearnConfig())
    monkeypatch.setattr(learn, "code_version", lambda parts: "0" * 16)
    assert model_key(paper, LearnConfig()) != k0


def test_a_map_made_for_another_character_is_refused(paper, default, tmp_path):
    cfg = LearnConfig(samples=100)
    _, info = load_or_learn(paper, cfg, tmp_path)
    other = model_path(default, cfg, tmp_path)
    shutil.copy(info["path"], other)
    # Refused (never used) with a warning naming the mismatch, and relearned into place.
    model, info2 = load_or_learn(default, cfg, tmp_path)
    assert not info2["cached"] and "key" in info2["warnings"][0] and "refused" in info2["warnings"][0]
    reused, info3 = load_or_learn(default, cfg, tmp_path)
    assert info3["cached"] and reused.meta_["character"] == "default" and np.array_equal(reused.X_, model.X_)
    with pytest.raises(SchemaError, match="key"):
        learn.load_cached_map(Path(info["path"]), default, cfg)


def test_a_byo_models_bytes_are_in_the_key(tmp_path):
    urdf = Path(__file__).with_name("test_character.py").read_text().split('URDF = """', 1)[1].split('"""', 1)[0]
    (tmp_path / "arm3.urdf").write_text(urdf)
    (tmp_path / "arm3.yaml").write_text(
        "model: arm3.urdf\nroot: fixed\narms:\n  right:\n    shoulder: base\n    joints: [shoulder, elbow, wrist]\n"
        "    end_effector: hand\n    end_offset: [0, 0, -0.1]\n"
    )
    c = Character.load(tmp_path / "arm3.yaml")
    k0 = model_key(c, LearnConfig())
    (tmp_path / "arm3.urdf").write_text(urdf.replace('<robot name="arm3">', '<robot name="arm3"><!-- v2 -->'))
    assert model_key(c, LearnConfig()) != k0
    model, stats = learn_map(c, LearnConfig(samples=200))
    assert model.n_state_ == 3 and stats["samples"] == 200


def test_default_models_dir_is_in_the_checkout():
    assert default_models_dir() == ROOT / "data" / "models"


# -- dsmc learn ---------------------------------------------------------------------------------


def test_cli_learns_then_reuses(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "pipeline", "learn", "--character", "paper6dof", "--samples", "800",
           "--models", str(tmp_path), "--no-progress"]
    first = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert first.returncode == 0, first.stderr
    files = sorted(tmp_path.glob("paper6dof-active-p800-s0-*.npz"))
    assert len(files) == 1 and f"map: {files[0]}" in first.stdout
    assert "learned" in first.stdout and "800 samples" in first.stdout and "acceptance" in first.stdout
    second = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert second.returncode == 0, second.stderr
    assert "reused the cached map" in second.stdout and f"map: {files[0]}" in second.stdout
    bad = subprocess.run(cmd + ["--samples", "0"], capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert bad.returncode == 2 and bad.stderr.strip().startswith("error: ") and "learn.samples" in bad.stderr
