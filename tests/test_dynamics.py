"""The body's dynamics learned from motor babbling (pipeline/sim/dynamics.py), cached (pipeline/learn.py), and
``track.dynamics`` in both loops, on the real DART characters."""

from __future__ import annotations

import dataclasses
import json
import zipfile

import numpy as np
import pytest

from pipeline import learn
from pipeline.config import Config, load_config
from pipeline.errors import ConfigError, SchemaError
from pipeline.sim import dynamics as dyn
from pipeline.sim.control import make_provider
from pipeline.track import Plan, track

SMALL = {"ARM_POSTURES": 60, "BODY_POSTURES": 0}


@pytest.fixture(scope="module")
def small_dynamics(paper):
    """The paper6dof character's dynamics from 300 babbled postures (about 2 s)."""
    model, stats = dyn.babble(paper, arm_postures=300, body_postures=0)
    return model, stats


def _postures(ch, n: int, seed: int, share: float = 0.1) -> np.ndarray:
    """``(n, n_dofs)``: both arms drawn from the middle of their ranges, the rest neutral."""
    rng = np.random.default_rng(seed)
    Q = np.tile(ch.neutral, (n, 1))
    for s in ch.sides:
        a = ch.arms[s]
        span = a.upper - a.lower
        Q[:, a.dofs] = rng.uniform(a.lower + share * span, a.upper - share * span, (n, a.n))
    return Q


def test_probes_identify_darts_inertia_and_gravity_exactly(default):
    ch = default.clone()
    for q in _postures(ch, 20, seed=3):  # one without contact (its forces would enter the probes)
        ch.set_positions(q)
        if ch.deepest_contact()[0] == 0.0:
            break
    dofs = np.setdiff1d(np.arange(ch.n_dofs), ch.root_dofs)
    M, g = dyn.probe(ch, q, dofs)
    ch.set_positions(q)
    M_true = ch.mass_matrix()[np.ix_(dofs, dofs)]
    # The finger joints' springs and dampers are integrated implicitly: a probe sees M + dt D + dt^2 K there.
    fingers = np.isin(dofs, ch.finger_dofs)
    for i in np.flatnonzero(fingers):
        d = ch.skeleton.getDof(int(dofs[i]))
        M_true[i, i] += ch.dt * d.getDampingCoefficient() + ch.dt**2 * d.getSpringStiffness()
    np.testing.assert_allclose(M, M_true, atol=1e-9)
    np.testing.assert_allclose(g, ch.gravity_forces()[dofs], atol=1e-8)
    # The probe leaves the character at rest in the posture.
    np.testing.assert_array_equal(ch.positions(), q)
    assert not ch.velocities().any()


def test_learned_static_torque_and_inertia_match_dart_on_held_out_postures(paper, small_dynamics):
    model, stats = small_dynamics
    ch = paper.clone()
    Q = _postures(ch, 60, seed=11)
    tau, m, M = model.query(Q)
    G, D = [], []
    for q in Q:
        ch.set_positions(q)
        G.append(ch.gravity_forces())
        D.append(np.diag(ch.mass_matrix()))
    G, D = np.array(G), np.array(D)
    for s in ch.sides:
        d = ch.arms[s].dofs[:4]  # shoulder and elbow: the joints that carry the arm
        err = np.sqrt(((tau[:, d] - G[:, d]) ** 2).mean()) / np.sqrt((G[:, d] ** 2).mean())
        assert err < 0.1, (s, err)
        rel = np.median(np.abs(m[:, d] - D[:, d]) / D[:, d])
        assert rel < 0.1, (s, rel)
    # The learned inertia matrix is symmetric and positive definite, and its diagonal is the one reported.
    np.testing.assert_allclose(M, M.transpose(0, 2, 1), atol=1e-12)
    assert np.linalg.eigvalsh(M).min() > 0
    np.testing.assert_allclose(np.einsum("mii->mi", M), m[:, model.block_dofs], rtol=1e-9)
    # The single-posture queries of the sensory loop agree with the batched one.
    np.testing.assert_allclose(model.static_torque(Q[0]), tau[0], atol=1e-9)
    # (within the path query's projection onto positive definite matrices, which moves a light wrist's a little)
    np.testing.assert_allclose(model.inertia_diagonal(Q[0]), m[0], rtol=0.05)
    # The pid view keeps the inertias and drops every feed-forward.
    bare = model.without_static()
    t2, m2, _ = bare.query(Q[:3], np.ones((3, ch.n_dofs)))
    assert not t2.any() and not bare.static_torque(Q[0]).any()
    np.testing.assert_allclose(m2, m[:3], rtol=1e-12)


def test_the_cache_is_reused_then_refused_when_tampered_or_of_another_schema(paper, tmp_path, monkeypatch):
    for k, v in SMALL.items():
        monkeypatch.setattr(dyn, k, v)
    a, info = learn.load_or_learn_dynamics(paper, models_dir=tmp_path)
    assert not info["cached"] and info["learn_seconds"] > 0
    path = learn.dynamics_path(paper, tmp_path)
    assert path.exists() and path.with_suffix(".json").exists()
    b, info = learn.load_or_learn_dynamics(paper, models_dir=tmp_path)
    assert info["cached"] and info["learn_seconds"] == 0.0 and not info["warnings"]
    q = _postures(paper, 4, seed=1)
    np.testing.assert_array_equal(a.query(q)[0], b.query(q)[0])
    # Other babbling settings are another key: another file, learned afresh.
    monkeypatch.setattr(dyn, "ARM_POSTURES", 61)
    assert learn.dynamics_path(paper, tmp_path) != path
    monkeypatch.setattr(dyn, "ARM_POSTURES", 60)
    # A file of another schema version is refused on load, and relearned into place by the cache.
    with zipfile.ZipFile(path) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    meta = json.loads(np.lib.format.read_array(__import__("io").BytesIO(members["meta.npy"])).tobytes())
    meta["schema_version"] = dyn.DYNAMICS_SCHEMA_VERSION + 1
    arrays = {n.removesuffix(".npy"): np.lib.format.read_array(__import__("io").BytesIO(d)) for n, d in members.items()}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    from pipeline.canonical.files import save_npz_atomic

    save_npz_atomic(path, arrays)
    with pytest.raises(SchemaError):
        dyn.LearnedDynamics.load(path)
    c, info = learn.load_or_learn_dynamics(paper, models_dir=tmp_path)
    assert not info["cached"] and "refused" in info["warnings"][0]
    # A truncated file likewise (refused on load; the cache would relearn it as above).
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(SchemaError):
        dyn.LearnedDynamics.load(path)


def test_a_bad_dynamics_value_is_one_config_error():
    with pytest.raises(ConfigError, match="track.dynamics"):
        load_config(None, ["track.dynamics=analytic"])
    assert Config().track.dynamics == "model"


def test_learned_variants_need_their_model():
    with pytest.raises(ValueError, match="learned dynamics"):
        dyn.for_variant(None, "learned")
    assert dyn.for_variant(None, "model") is None


def _circle(ch, side: str, duration: float = 1.5, rate: float = 100.0):
    t = np.arange(int(duration * rate) + 1) / rate
    c = ch.shoulder_point(side) + np.array([0.35, 0.0, -0.25])
    a = 2 * np.pi * 0.7 * t
    return t, c + 0.08 * np.stack([np.zeros_like(a), np.cos(a), np.sin(a)], axis=1)


@pytest.mark.parametrize("loop", ["planned", "sensory"])
def test_every_dynamics_variant_tracks_a_circle_without_diverging(paper, small_dynamics, loop):
    from pipeline import metrics

    model, _ = small_dynamics
    base = Config()
    provider = make_provider("jacobian", jacobian=base.track.jacobian)
    t, p = _circle(paper, "right")
    plans = {"right": Plan("right", [(t[::5], p[::5])])}
    L = paper.arms["right"].length
    errs = {}
    for variant in ("model", "learned", "pid"):
        cfg = dataclasses.replace(base, track=dataclasses.replace(base.track, loop=loop, dynamics=variant))
        res = track(paper, provider, plans, cfg, "jacobian", dynamics=model)
        assert res.status == "ok", (variant, res.error)
        m = metrics.arm_metrics(res.times, res.end_points["right"], [(t, p)], res.arms["right"].targets, L)
        errs[variant] = m["rmse_lag_rel"]
    # The planned loop follows its path as well with what the body learned as with DART's model.
    bound = 0.02 if loop == "planned" else 0.05
    assert all(e < bound for e in errs.values()), errs
    if loop == "planned":
        assert errs["learned"] < 1.5 * errs["model"] + 1e-3, errs
    # model is today's loop: without the learned model it runs, and a learned variant refuses to.
    cfg = dataclasses.replace(base, track=dataclasses.replace(base.track, loop=loop, dynamics="learned"))
    with pytest.raises(ValueError, match="learned dynamics"):
        track(paper, provider, plans, cfg, "jacobian")


def test_the_ablation_refuses_an_unknown_cell_in_one_line(capsys):
    from pipeline.cli import main

    assert main(["bench", "ablation", "--loops", "planned,open", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--loops" in err[0] and "planned, sensory" in err[0], err
