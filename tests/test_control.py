"""PID inverse dynamics and the Jacobian reaching baseline on the real DART character."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from pipeline.config import PIDConfig, TrackConfig
from pipeline.errors import SimulationDiverged
from pipeline.sim.character import Character
from pipeline.sim.control import PID, Controller, JacobianDirection, PIDGains
from pipeline.sim.tasks import reach, reach_problems, wilson_interval

CFG = TrackConfig()


def _controller(default: Character, pid: PIDConfig = CFG.pid) -> Controller:
    """The baseline under the reach benchmark's loop (``track.reach``)."""
    return Controller(default, JacobianDirection(), CFG.reach, pid, kin_every=CFG.kin_every,
                      max_joint_velocity=CFG.max_joint_velocity)


def _home(default: Character) -> np.ndarray:
    """Every DoF at its neutral posture (fingers included), so runs start from the same state."""
    ch = Character.load(default.name)
    q = ch.positions().copy()
    for s in ch.sides:
        q[ch.arms[s].dofs] = ch.arms[s].neutral
    return q


def test_gains_place_a_triple_pole():
    g = PIDGains.from_inertia(np.array([0.4, 0.0001]), 4.0, np.array([80.0, 10.0]), floor=0.002)
    w = 2 * math.pi * 4
    np.testing.assert_allclose(g.kp, [3 * 0.4 * w**2, 3 * 0.002 * w**2])
    np.testing.assert_allclose(g.kd, [3 * 0.4 * w, 3 * 0.002 * w])
    np.testing.assert_allclose(g.ki, [0.4 * w**3, 0.002 * w**3])
    # The closed loop m s^3 + Kd s^2 + Kp s + Ki has all three roots at -w.
    roots = np.roots([0.4, g.kd[0], g.kp[0], g.ki[0]])
    np.testing.assert_allclose(roots.real, -w, rtol=1e-3)


def test_wilson_interval_matches_the_reference_values():
    lo, hi = wilson_interval(5, 1000)
    assert lo == pytest.approx(0.00214, abs=2e-4) and hi == pytest.approx(0.01165, abs=2e-4)
    assert wilson_interval(0, 1000)[0] == 0.0


def test_pid_wraps_angles_and_uses_the_log_map_for_ball_joints():
    gains = PIDGains(np.ones(3), np.zeros(3), np.zeros(3), np.full(3, 1e9))
    pid = PID(gains, 0.001, ball_groups=[[0, 1, 2]])
    q = np.array([0.0, 0.0, 3.0])
    q_d = np.array([0.0, 0.0, -3.0])
    e = pid.error(q_d, q)
    # A 6 rad coordinate difference about one axis is a 2pi - 6 = 0.283 rad rotation the short way.
    np.testing.assert_allclose(e, [0, 0, 2 * math.pi - 6.0], atol=1e-9)
    # From the identity, the error is the target's own rotation vector (the log map inverts the exponential).
    r = np.array([0.3, -0.2, 0.5])
    np.testing.assert_allclose(pid.error(r, np.zeros(3)), r, atol=1e-12)
    # Several ball joints are taken at once, each in its own triple.
    two = PID(PIDGains(np.ones(6), np.zeros(6), np.zeros(6), np.full(6, 1e9)), 0.001, ball_groups=[[0, 1, 2], [3, 4, 5]])
    np.testing.assert_allclose(two.error(np.concatenate([r, q_d]), np.concatenate([np.zeros(3), q])),
                               np.concatenate([r, e]), atol=1e-12)
    # A continuous joint takes the short way round; a bounded one cannot pass through its limit.
    one = PIDGains(np.ones(1), np.zeros(1), np.zeros(1), np.full(1, 1e9))
    continuous = PID(one, 0.001, wrap=np.array([True]))
    np.testing.assert_allclose(continuous.error(np.array([3.1]), np.array([-3.1])), [6.2 - 2 * math.pi], atol=1e-12)
    bounded = PID(one, 0.001)
    np.testing.assert_allclose(bounded.error(np.array([3.1]), np.array([-3.1])), [6.2], atol=1e-12)


def test_pid_integral_is_of_the_error_and_clamped():
    gains = PIDGains(np.zeros(1), np.zeros(1), np.ones(1), np.full(1, 2.0))
    pid = PID(gains, 0.01)
    for _ in range(10):
        pid.torque(np.array([0.5]), np.zeros(1), np.zeros(1), np.zeros(1))
    assert pid.integral[0] == pytest.approx(0.05)
    for _ in range(1000):
        tau = pid.torque(np.array([0.5]), np.zeros(1), np.zeros(1), np.zeros(1))
    assert pid.integral[0] == pytest.approx(1.0)  # tau_max / (2 Ki)
    assert tau[0] <= 2.0


def _elbow_step(default: Character, pid: PIDConfig, step: float = 0.3) -> tuple[float, float, float]:
    """A step of the elbow's reference: ``(overshoot fraction, 2% settling time s, final error rad)``."""
    ctl = _controller(default, pid)
    ctl.reset(_home(default))
    arm = default.arms["right"]
    j = next(i for i, n in enumerate(arm.dof_names) if "elbow" in n.lower())
    loop = ctl.loops["right"]
    start = float(loop.q_ref[j])
    goal = start + (step if start + step < arm.upper[j] else -step)
    loop.q_ref[j] = goal
    loop.q_prev[j] = goal
    ctl._pack()
    trace = []
    for _ in range(1000):
        ctl.step()
        trace.append(default.positions()[arm.dofs[j]])
    trace = np.array(trace)
    frac = (trace - start) / (goal - start)
    overshoot = max(0.0, float(frac.max()) - 1.0)
    late = np.nonzero(np.abs(frac - 1.0) > 0.02)[0]
    settling = (late[-1] + 1) * default.dt if late.size else 0.0
    return overshoot, settling, abs(float(trace[-1]) - goal)


def test_elbow_step_response(default):
    """PID + gravity compensation on the real arm: a critically damped step, settling in about 4/omega."""
    overshoot, settling, final = _elbow_step(default, CFG.pid)
    omega = 2 * math.pi * CFG.reach.bandwidth_hz
    assert overshoot < 0.05, overshoot
    assert settling < 1.6 * 4 / omega, settling
    assert final < 0.003
    # Without the setpoint weighting the integral's zero gives the textbook PID overshoot.
    plain, _, _ = _elbow_step(default, dataclasses.replace(CFG.pid, reference_weight=1.0))
    assert plain > 0.1 and plain > overshoot


def test_reaching_run_succeeds_and_is_deterministic(default):
    problems = reach_problems(default, "right", 4, "central", seed=3)
    again = reach_problems(default, "right", 4, "central", seed=3)
    np.testing.assert_array_equal(problems.targets, again.targets)
    ctl = _controller(default)
    arm = default.arms["right"]
    home = _home(default)

    def run(i):
        q = home.copy()
        q[arm.dofs] = problems.q0[i]
        ctl.reset(q)
        return reach(ctl, "right", problems.targets[i], CFG.reach)

    results = [run(i) for i in range(4)]
    assert all(r.success for r in results), results
    assert all(r.error_m < 0.01 * arm.length for r in results)
    assert all(0.05 < r.time_s < 4.0 for r in results)
    assert run(1) == results[1]
    # The built-in arm's central reaches keep the explicit derivative (dt lambda_max(M^-1 Kd) under 2): as before.
    assert ctl.gain_updates > 5 * 4 and ctl.implicit_updates == 0


def test_divergence_is_detected(default):
    ctl = _controller(default)
    qd = np.zeros(default.n_dofs)
    qd[default.arms["right"].dofs[0]] = 500.0
    default.set_velocities(qd)
    with pytest.raises(SimulationDiverged, match="rad/s"):
        ctl.step()
    q = default.positions().copy()
    q[0] = np.nan
    ctl.reset()
    default.set_positions(q)
    with pytest.raises(SimulationDiverged):
        ctl.step()
    ctl.reset(np.zeros(default.n_dofs))


def test_gravity_compensation_switch_changes_the_sag(default):
    """Holding the neutral posture: PID-only sags more than PID + gravity compensation early on."""
    sags = {}
    for gc in (True, False):
        ctl = _controller(default, dataclasses.replace(CFG.pid, gravity_compensation=gc))
        ctl.reset(_home(default))
        p0 = default.end_point("right").copy()
        for _ in range(100):
            ctl.step()
        sags[gc] = float(np.linalg.norm(default.end_point("right") - p0))
    assert sags[True] < sags[False]


def test_inv3_matches_numpy():
    from pipeline.sim.control import _inv3

    rng = np.random.default_rng(1)
    for _ in range(20):
        a = rng.normal(size=(3, 3)) + 3 * np.eye(3)
        np.testing.assert_allclose(_inv3(a), np.linalg.inv(a), rtol=1e-10, atol=1e-12)


def test_gain_schedule_follows_the_inertia(default):
    """With track.gain_schedule_every the PID gains follow the current posture's inertia (from the first
    tick on, every so many ticks); with 0 they stay those of the reset posture."""
    arm = default.arms["right"]
    home = _home(default)
    bent, straight = home.copy(), home.copy()
    bent[arm.dofs[3]] = 2.0  # elbow flexed: small shoulder inertia
    straight[arm.dofs[3]] = 0.0  # extended: large
    for schedule in (1, 10, 0):
        pid = dataclasses.replace(CFG.pid, gain_schedule_every=schedule)
        ctl = _controller(default, pid)
        ctl.reset(bent)
        kp0 = ctl.pid.gains.kp.copy()
        default.set_positions(straight)
        want = PIDGains.from_inertia(
            np.diag(default.mass_matrix()), CFG.reach.bandwidth_hz, ctl.pid.gains.tau_max, pid.inertia_floor
        ).kp
        ctl.step()  # a tick: the gains are re-derived here, at the posture before the physics step
        got = ctl.pid.gains.kp[arm.dofs]
        if schedule:
            np.testing.assert_allclose(got, want[arm.dofs], rtol=1e-12)
            assert got[0] > 1.5 * kp0[arm.dofs][0]
        else:
            np.testing.assert_array_equal(got, kp0[arm.dofs])
