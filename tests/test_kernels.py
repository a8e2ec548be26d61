"""The follower's compiled arithmetic (pipeline/sim/kernels.py) against the numpy expressions it replaces, on
the real characters in DART: the same numbers bit for bit, the same divergence checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.errors import SimulationDiverged
from pipeline.sim.fast import check_state
from pipeline.sim.kernels import driven_torques, follower_accelerations
from pipeline.sim.plan import JointPath, PathFollower, saturated_torques


def _numpy_step(f: PathFollower, q_all: np.ndarray, qd_all: np.ndarray, integral: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The follower's law in numpy, as it was written before it was compiled: ``(tau (n_dofs,), integral)``."""
    ch, k, dofs = f.ch, f.k, f.dofs
    check_state(q_all, qd_all * ch.speed_watched, f.max_joint_velocity, ch.dof_names)
    e = f._q_d[k] - q_all[dofs]
    ed = f._qd_d[k] - qd_all[dofs]
    integral = np.clip(integral + e * f._dt, -f._i_bound, f._i_bound)
    acc = f._qdd_d[k] + f._kd * ed + f._kp * e + f._ki * integral
    full = np.zeros(ch.n_dofs)
    full[dofs] = acc
    tau_a = ch.fast.inverse_dynamics(full)[dofs]
    if (np.abs(tau_a) > f._tau_max).any():
        m = ch.fast.mass_matrix()[np.ix_(dofs, dofs)]
        tau_a = saturated_torques(m, acc, tau_a - m @ acc, f._tau_max)
        sat = np.abs(tau_a) >= f._tau_max
        integral[sat] -= e[sat] * f._dt[sat]
    tau = np.zeros(ch.n_dofs)
    tau[dofs] = tau_a
    return tau, integral


def _swinging_follower(ch, seconds: float, amplitude: float) -> PathFollower:
    """Both arms of ``ch`` on a joint path that swings every joint by ``amplitude`` rad (within its limits)."""
    ch.reset()
    paths = {}
    t = np.linspace(0.0, seconds, 26)
    for s in ch.sides:
        arm = ch.arms[s]
        mid = np.clip(arm.neutral, arm.lower + amplitude, arm.upper - amplitude)
        phase = np.arange(arm.n)[None, :]
        paths[s] = JointPath(s, t, mid + amplitude * np.sin(2 * math.pi * t[:, None] / seconds + phase), np.zeros(len(t)), 0)
        ch.fast.set_arm_positions(s, paths[s].q[0])
    return PathFollower(ch, paths, 0.0, int(round(seconds / ch.dt)), bandwidth_hz=10.0, max_joint_velocity=100.0)


@pytest.mark.parametrize("name", ["default", "paper"])
def test_the_follower_steps_as_its_numpy_law_bit_for_bit(name, request):
    """Stepped through a swing of both arms (the built-in character and the paper's arm), every step's torques
    and integral equal those of the law in numpy at the same state, to the bit."""
    ch = request.getfixturevalue(name).clone()
    f = _swinging_follower(ch, 0.3, 0.4)
    integral = f._integral.copy()
    saturated = 0
    for _ in range(300):
        q_all, qd_all = ch.positions().copy(), ch.velocities().copy()
        tau_ref, integral = _numpy_step(f, q_all, qd_all, integral)
        ch.set_positions(q_all)  # the reference's recursive pass changed no state; the follower's runs on it
        ch.set_velocities(qd_all)
        f.step()
        assert np.array_equal(f.tau, tau_ref)
        assert np.array_equal(f._integral, integral)
        saturated += bool((np.abs(f.tau[f.dofs]) >= f._tau_max).any())
    # The arms followed the swing (the law is not vacuous: each joint within a third of the 0.4 rad amplitude of
    # where it should be after travelling over 0.5 rad), and the saturated branch was taken.
    assert np.abs(ch.positions()[f.dofs] - f._q_d[f.k]).max() < 0.4 / 3
    assert np.ptp(f._q_d[: f.k], axis=0).max() > 0.5
    assert saturated > 0
    # The follower passes the argument types kernels.py warms at import: one compiled version of each, so no
    # track compiles or loads another.
    assert len(follower_accelerations.signatures) == 1 and len(driven_torques.signatures) == 1


def test_the_accelerations_kernel_refuses_a_state_the_check_refuses(default):
    """A non-finite position or a watched joint past the speed bound: the kernel returns False and writes
    nothing; the follower's step then raises the check's error, naming the joint."""
    ch = default.clone()
    f = _swinging_follower(ch, 0.3, 0.4)
    q_all, qd_all = ch.positions().copy(), ch.velocities().copy()
    args = (f._watched, f._max_speed2, f._q_d, f._qd_d, f._qdd_d, f.dofs, f._integral, f._i_lower, f._i_bound,
            f._kp, f._kd, f._ki, f._dt)
    acc, e = np.full(ch.n_dofs, 7.0), np.full(len(f.dofs), 7.0)
    assert follower_accelerations(0, q_all, qd_all, *args, acc, e)
    assert not np.array_equal(e, np.full(len(f.dofs), 7.0))
    fast_dof = int(f.dofs[3])
    for bad_q, bad_qd in ((np.nan, 0.0), (0.0, 150.0)):
        q, qd = q_all.copy(), qd_all.copy()
        q[fast_dof] += bad_q
        qd[fast_dof] = bad_qd
        acc, e = np.full(ch.n_dofs, 7.0), np.full(len(f.dofs), 7.0)
        assert not follower_accelerations(0, q, qd, *args, acc, e)
        assert (acc == 7.0).all() and (e == 7.0).all()
    # A passive finger's speed does not count (Character.speed_watched), as in check_state.
    finger = int(ch.finger_dofs[0])
    qd = qd_all.copy()
    qd[finger] = 150.0
    assert follower_accelerations(0, q_all, qd, *args, np.zeros(ch.n_dofs), np.zeros(len(f.dofs)))
    vel = qd_all.copy()
    vel[fast_dof] = 150.0
    ch.set_velocities(vel)
    with pytest.raises(SimulationDiverged, match=f"joint speed 150 rad/s at {ch.dof_names[fast_dof]}"):
        f.step()


def test_the_torques_kernel_keeps_the_driven_dofs_and_flags_a_limit():
    """Zero outside the driven DoFs, the forces themselves on them (a fresh array); saturated where one exceeds
    its limit in magnitude, not where it equals it."""
    forces = np.array([1.0, -2.0, 3.0, -4.0, 5.0])
    dofs = np.array([1, 3], dtype=np.int64)
    tau, saturated = driven_torques(forces, dofs, np.array([2.0, 4.0]))
    assert tau.tolist() == [0.0, -2.0, 0.0, -4.0, 0.0] and not saturated and tau is not forces
    tau, saturated = driven_torques(forces, dofs, np.array([2.0, 3.9]))
    assert saturated
