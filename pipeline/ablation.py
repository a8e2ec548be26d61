"""What each part of the controller buys (``dsmc bench ablation``, ``dsmc bench dynamics``).

The ablation runs the DSMC in each loop (``track.loop``: planned, sensory) with each body dynamics
(``track.dynamics``: model, learned, pid) on the bundled samples and on the reach benchmark; the dynamics
benchmark measures what learning the dynamics costs and how well they match DART's. Measured, never asserted.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.config import Config

LOOPS = ("planned", "sensory")
DYNAMICS = ("model", "learned", "pid")


def _with(cfg: Config, **track: Any) -> Config:
    return dataclasses.replace(cfg, track=dataclasses.replace(cfg.track, **track))


# -- the bundled samples -----------------------------------------------------------------------------


def _sample_cell(cfg: Config, inputs: Sequence[str], models: str | None) -> dict[str, Any]:
    """One (loop, dynamics) cell on every input: per capture and arm the wrist's ``rmse_lag_rel``, targets reached,
    torque RMS, the body's ``mpjpe_mm`` and the simulation's real-time factor (``dsmc run``'s own metrics)."""
    from pipeline.ingest import expand_inputs
    from pipeline.run import _Stages, run_one

    st = _Stages(cfg, models)
    st.dynamics()  # learned (or loaded) before any timing
    rows = []
    t_cell = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="dsmc-ablation-") as tmp:
        for path, _ in expand_inputs(inputs):
            name = f"{path.stem}_{path.suffix.lstrip('.')}"
            m = run_one(path, name, Path(tmp), st)
            res, sim = m["results"]["dsmc"], m["simulation"]["dsmc"]
            arms = {side: {"rmse_lag_rel": r.get("rmse_lag_rel"), "targets": r.get("targets"),
                           "targets_reached": r.get("targets_reached"), "torque_rms_nm": r.get("torque_rms_nm")}
                    for side, r in res.items() if side in ("left", "right")}
            rows.append({"capture": name, "status": m["status"], "error": m["error"], "duration_s": m["duration_s"],
                         "arms": arms, "mpjpe_mm": res.get("body", {}).get("mpjpe_mm"),
                         "real_time_factor": sim["real_time_factor"], "track_seconds": sim["seconds"]})
    return {"captures": rows, "seconds": time.perf_counter() - t_cell}


# -- the reach benchmark in either loop --------------------------------------------------------------


def _step_law_path(s0: np.ndarray, target: np.ndarray, v_max: float, k_e: float, tol: float, every_s: float):
    """The reach's hand path for the planned loop: a straight line from ``s0`` to ``target`` ``(3,)`` m on which the
    distance left falls as the sensory loop's step law asks (``dr/dt = -min(v_max, k_e r)``) until ``tol``:
    ``(times (K,) s, points (K, 3) m)`` every ``every_s``."""
    d = float(np.linalg.norm(target - s0))
    knee = v_max / k_e
    t_lin = max(0.0, d - knee) / v_max
    T = t_lin + math.log(max(min(d, knee), tol) / tol) / k_e
    times = np.arange(0.0, T + every_s, every_s)
    r = np.where(times <= t_lin, d - v_max * times, min(d, knee) * np.exp(-k_e * (times - t_lin)))
    r[-1] = 0.0
    return times, target + (s0 - target)[None, :] * (r / max(d, 1e-12))[:, None]


def _planned_reach(ch, provider, side: str, q: np.ndarray, target: np.ndarray, cfg: Config, dynamics):
    """One reach in the planned loop: the outer loop plans the arm's path to ``target`` kinematically
    (:func:`pipeline.sim.plan.plan_arm`, the reach's step law), the body follows it (``track.reach.bandwidth_hz``),
    and the reach is judged as in the sensory loop (:func:`pipeline.sim.tasks.reach`: success within
    ``success_tol``, else the time limit or stagnation)."""
    from pipeline.errors import SimulationDiverged
    from pipeline.sim.plan import PathFollower, plan_arm
    from pipeline.sim.tasks import ReachResult, joints_at_limits

    rc, tc = cfg.track.reach, cfg.track
    arm = ch.arms[side]
    L = arm.length
    tol = rc.success_tol * L
    ch.set_positions(q)
    ch.set_velocities(np.zeros(ch.n_dofs))
    s0 = ch.end_point(side)
    every = tc.kin_every * tc.plan.every * ch.dt
    times, points = _step_law_path(s0, target, rc.v_max, rc.k_e, 0.5 * tol, every)
    planner = ch.clone()
    path = plan_arm(planner, provider, side, times, points, q[arm.dofs], tc.plan, rc, tc.kin_every)
    n_max = int(round(rc.time_limit_s / ch.dt))
    ctl = PathFollower(ch, {side: path}, 0.0, n_max, bandwidth_hz=rc.bandwidth_hz,
                       max_joint_velocity=tc.max_joint_velocity, dynamics=dynamics)
    window = max(1, int(round(rc.stagnation_s / (tc.kin_every * ch.dt))))
    history: list[float] = []
    reason, ticks = "timeout", 0
    fast = ch.fast
    try:
        for k in range(n_max):
            ctl.step()
            if (k + 1) % tc.kin_every == 0:
                ticks += 1
                e = target - fast.end_point(side)
                r = math.sqrt(float(e @ e))
                if r < tol:
                    return ReachResult(True, (k + 1) * ch.dt, r, "", joints_at_limits(ch, arm), ticks)
                history.append(r)
                if len(history) > window and history[-window - 1] - r < rc.stagnation_frac * L:
                    reason = "stagnation"
                    break
    except SimulationDiverged as exc:
        reason = f"diverged: {exc}"
    r = float(np.linalg.norm(target - ch.end_point(side))) if "diverged" not in reason else float("nan")
    return ReachResult(False, ctl.k * ch.dt, r, reason, joints_at_limits(ch, arm), ticks)


def _reach_cell(cfg: Config, ch, model, dynamics_model, problems, side: str, progress) -> dict[str, Any]:
    from pipeline.bench import _provider, _reach_once, _summarise
    from pipeline.sim.control import Controller
    from pipeline.sim.dynamics import for_variant

    tc = cfg.track
    dyn = for_variant(dynamics_model, tc.dynamics)
    provider = _provider(cfg, "dsmc", model)
    t0, c0 = time.perf_counter(), time.process_time()
    if tc.loop == "sensory":
        ctl = Controller(ch, provider, tc.reach, tc.pid, kin_every=tc.kin_every,
                         max_joint_velocity=tc.max_joint_velocity, dynamics=dyn)
        outcomes, implicit = _reach_once(ch, ctl, problems, side, tc.reach, progress)
    else:
        implicit = None
        q_home = ch.neutral.copy()
        outcomes = []
        idx = range(len(problems.targets))
        for i in progress(idx) if progress else idx:
            q = q_home.copy()
            q[ch.arms[side].dofs] = problems.q0[i]
            outcomes.append(_planned_reach(ch, provider, side, q, problems.targets[i], cfg, dyn))
    out = _summarise(outcomes, implicit, ch.arms[side].length)
    out.update(seconds=time.perf_counter() - t0, cpu_seconds=time.process_time() - c0)
    return out


# -- the ablation --------------------------------------------------------------------------------------


def bench_ablation(
    cfg: Config, inputs: Sequence[str], *, loops: Sequence[str] = LOOPS, dynamics: Sequence[str] = DYNAMICS,
    protocols: Sequence[str] = ("central", "full"), targets: int = 1000, seed: int = 0, side: str = "right",
    models: str | None = None, parts: Sequence[str] = ("samples", "reach"),
    progress: Callable[[Iterable], Iterable] | None = None, log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The DSMC in every loop x dynamics cell: on ``inputs`` (``dsmc run``'s metrics) and on the reach benchmark
    (each protocol, ``targets`` seeded problems; the map of ``learn``, by default the active learner's 20,000
    samples). Each cell records its wall and CPU seconds; ``log`` gets one line per cell as it ends."""
    from pipeline.learn import load_or_learn, load_or_learn_dynamics
    from pipeline.sim.character import Character
    from pipeline.sim.tasks import reach_problems

    say = log or (lambda _line: None)
    ch = Character.load(cfg.character.name, dt=cfg.track.dt, height_m=cfg.character.height_m)
    model, _ = load_or_learn(ch, cfg.learn, models_dir=models)
    dyn_model, dyn_info = load_or_learn_dynamics(ch, models_dir=models)
    out: dict[str, Any] = {"benchmark": "ablation", "character": ch.name, "learner": cfg.learn.learner,
                           "samples": cfg.learn.samples, "dynamics_model": dyn_info["path"], "cells": []}
    base = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, methods=("dsmc",)),
                               video=dataclasses.replace(cfg.video, enabled=False),
                               export=dataclasses.replace(cfg.export, enabled=False))
    for loop in loops:
        for dyn in dynamics:
            c = _with(base, loop=loop, dynamics=dyn)
            cell: dict[str, Any] = {"loop": loop, "dynamics": dyn}
            if "samples" in parts:
                cell["samples"] = _sample_cell(c, inputs, models)
                say(f"{loop}/{dyn}: samples in {cell['samples']['seconds']:.0f} s")
            if "reach" in parts:
                cell["reach"] = {}
                for protocol in protocols:
                    problems = reach_problems(ch, side, targets, protocol, seed)
                    r = _reach_cell(c, ch.clone(), model, dyn_model, problems, side, progress)
                    cell["reach"][protocol] = r
                    say(f"{loop}/{dyn}: reach {protocol} {r['failures']}/{r['targets']} failed in {r['seconds']:.0f} s")
            out["cells"].append(cell)
    from pipeline.bench import _machine

    out["machine"] = _machine()
    return out


# -- learning the dynamics --------------------------------------------------------------------------


def bench_dynamics(cfg: Config, *, character: str | None = None, queries: int = 300, seed: int = 7) -> dict[str, Any]:
    """Learning the dynamics afresh (process CPU seconds, one core), their memory, query latency (the sensory
    loop's per-tick static torque and gain inertias, the planned loop's path rows), and their error against
    DART's gravity torque and mass-matrix diagonal at ``queries`` fresh postures (both arms drawn from the
    middle 90% of their ranges, the trunk upright, the fingers at rest)."""
    from pipeline.bench import _machine
    from pipeline.sim.character import Character
    from pipeline.sim.dynamics import babble

    ch = Character.load(character or cfg.character.name, dt=cfg.track.dt, height_m=cfg.character.height_m)
    model, stats = babble(ch)
    rng = np.random.default_rng(seed)
    body = ch.clone()
    body.reset()
    Q, G, Md = [], [], []
    for _ in range(queries):
        q = body.neutral.copy()
        for s in body.sides:
            a = body.arms[s]
            span = a.upper - a.lower
            q[a.dofs] = rng.uniform(a.lower + 0.05 * span, a.upper - 0.05 * span)
        body.set_positions(q)
        Q.append(q)
        G.append(body.gravity_forces())
        Md.append(np.diag(body.mass_matrix()))
    Q, G, Md = np.array(Q), np.array(G), np.array(Md)

    # Process CPU time: this shared machine's wall clock runs at a half to a quarter of its speed under load.
    def timed(fn, n: int) -> float:
        ts = []
        for i in range(n):
            t0 = time.process_time()
            fn(Q[i % len(Q)])
            ts.append(time.process_time() - t0)
        return statistics.median(ts) * 1e6

    t0 = time.process_time()
    tau, m, _ = model.query(Q)
    path_us = (time.process_time() - t0) / len(Q) * 1e6
    errors = {}
    for s in ch.sides:
        d = ch.arms[s].dofs
        errors[s] = {
            "static_rms_error_nm": np.sqrt(((tau[:, d] - G[:, d]) ** 2).mean(axis=0)).tolist(),
            "gravity_rms_nm": np.sqrt((G[:, d] ** 2).mean(axis=0)).tolist(),
            "inertia_rel_error_median": np.median(np.abs(m[:, d] - Md[:, d]) / Md[:, d], axis=0).tolist(),
        }
    return {
        "benchmark": "dynamics", "character": ch.name, "learn_cpu_seconds": stats["seconds"],
        "babble_cpu_seconds": stats["babble_seconds"], "fit_cpu_seconds": stats["fit_seconds"],
        "postures": stats["postures"], "rejected": stats["rejected"], "probes": stats["probes"],
        "memory_bytes": model.nbytes(),
        "query_us": {"static_torque": timed(model.static_torque, queries),
                     "inertia_diagonal": timed(model.inertia_diagonal, queries), "path_row": path_us},
        "errors": errors, "fits": stats["groups"], "machine": _machine(),
    }
