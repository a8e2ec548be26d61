"""Benchmarks (``dsmc bench ...``): speed and memory measured, never asserted in tests."""

from __future__ import annotations

import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from pipeline.config import Config, IngestConfig
from pipeline.errors import PipelineError
from pipeline.provenance import versions


def _machine() -> dict[str, Any]:
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "code_version": versions(),
    }


def _peak_rss_mb(path: Path, cfg: IngestConfig) -> dict[str, float]:
    """Peak resident memory of reading ``path`` in a fresh interpreter (its own and its children's).

    A fresh process keeps earlier files' allocations out of the number; the baseline (an interpreter
    that imported the readers) is reported beside it.
    """
    payload = json.dumps({"file": str(path), "cfg": {"units": cfg.units, "up_axis": cfg.up_axis}})
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline.bench", payload], capture_output=True, text=True, timeout=600
    )
    if proc.returncode != 0:
        return {"peak_rss_mb": float("nan"), "baseline_rss_mb": float("nan")}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_ingest(
    inputs: Sequence[str],
    cfg: Config,
    repeat: int = 3,
    progress: Callable[[Iterable], Iterable] | None = None,
) -> dict[str, Any]:
    """Time each reader on each file (median of ``repeat`` runs) and measure its peak memory."""
    from pipeline.formats import read_capture
    from pipeline.ingest import expand_inputs

    files = [p for p, _ in expand_inputs(inputs)]
    t_all = time.perf_counter()
    results = []
    for path in progress(files) if progress else files:
        times = []
        entry: dict[str, Any] = {"file": path.name, "bytes": path.stat().st_size}
        try:
            for _ in range(max(1, repeat)):
                t0 = time.perf_counter()
                cap = read_capture(path, cfg.ingest)
                times.append(time.perf_counter() - t0)
        except PipelineError as exc:
            entry.update(status="failed", error=str(exc))
            results.append(entry)
            continue
        med = statistics.median(times)
        entry.update(
            status="ok",
            format=cap.source.format,
            frames=cap.n_frames,
            points=cap.n_points,
            seconds_median=med,
            seconds_min=min(times),
            frames_per_s=cap.n_frames / med,
            mb_per_s=entry["bytes"] / med / 1e6,
            **_peak_rss_mb(path, cfg.ingest),
        )
        results.append(entry)
    return {
        "benchmark": "ingest",
        "repeat": repeat,
        "machine": _machine(),
        "results": results,
        "seconds": time.perf_counter() - t_all,
    }


def format_ingest_table(result: dict[str, Any]) -> str:
    header = (
        f"{'file':<42} {'format':<6} {'MB':>6} {'frames':>7} {'ms':>8} {'MB/s':>7} {'peak MB':>8} {'base MB':>8}"
    )
    lines = [header, "-" * len(header)]
    for r in result["results"]:
        if r.get("status") != "ok":
            lines.append(f"{r['file']:<42} failed: {r.get('error', '')}")
            continue
        lines.append(
            f"{r['file']:<42} {r['format']:<6} {r['bytes'] / 1e6:>6.2f} {r['frames']:>7} "
            f"{1000 * r['seconds_median']:>8.1f} {r['mb_per_s']:>7.1f} {r['peak_rss_mb']:>8.1f} "
            f"{r['baseline_rss_mb']:>8.1f}"
        )
    return "\n".join(lines)


def _vm_hwm_mb() -> float:
    """This process's peak resident memory in MiB (VmHWM: unlike ru_maxrss, not inherited over exec)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _child(payload: str) -> None:
    import importlib

    from pipeline.formats import READERS, read_capture

    args = json.loads(payload)
    # Import the reader first, so the baseline holds the libraries and the peak only the parse.
    importlib.import_module(READERS[Path(args["file"]).suffix.lower()])
    base = _vm_hwm_mb()
    read_capture(Path(args["file"]), IngestConfig(**args["cfg"]))
    own = _vm_hwm_mb()
    # A child's ru_maxrss starts from its parent's size at fork, so this is an upper bound.
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(json.dumps({"peak_rss_mb": max(own, kids), "baseline_rss_mb": base}))


if __name__ == "__main__":
    _child(sys.argv[1])


# -- reaching (the paper's protocol) and stepping speed --------------------------------------------


def _provider(cfg: Config, method: str, model=None):
    """The direction provider of ``method`` with the config's settings (the map for ``dsmc``)."""
    from pipeline.sim.control import make_provider

    return make_provider(method, jacobian=cfg.track.jacobian, dsmc=cfg.track.dsmc, model=model,
                         model_side=cfg.learn.side, map_gain=cfg.experiment.dsmc_gain == "map")


def _reach_controller(ch, cfg: Config, provider):
    """A controller with the reach benchmark's loop (``track.reach``) and the PID design of ``track.pid``."""
    from pipeline.sim.control import Controller

    tc = cfg.track
    return Controller(ch, provider, tc.reach, tc.pid, kin_every=tc.kin_every, max_joint_velocity=tc.max_joint_velocity)


def _reach_once(ch, ctl, problems, side, track, progress):
    """Run every problem from its start posture (the other arm at neutral); outcomes in order, and the share of the
    controller's gain designs that left the derivative to DART's implicit damping (``control.IMPLICIT_ABOVE``)."""
    from pipeline.sim.tasks import reach

    arm = ch.arms[side]
    q_home = ch.neutral.copy()
    outcomes = []
    idx = range(len(problems.targets))
    for i in progress(idx) if progress else idx:
        q = q_home.copy()
        q[arm.dofs] = problems.q0[i]
        ctl.reset(q)
        outcomes.append(reach(ctl, side, problems.targets[i], track))
    return outcomes, ctl.implicit_updates / max(1, ctl.gain_updates)


def _summarise(outcomes, implicit_share: float | None, arm_length: float) -> dict[str, Any]:
    import numpy as np

    from pipeline.sim.tasks import wilson_interval

    n = len(outcomes)
    failures = [o for o in outcomes if not o.success]
    times = [o.time_s for o in outcomes if o.success]
    reasons: dict[str, int] = {}
    for o in failures:
        key = o.reason.split(":")[0]
        reasons[key] = reasons.get(key, 0) + 1
    return {
        "targets": n,
        "failures": len(failures),
        "failure_rate": len(failures) / n,
        "ci95": list(wilson_interval(len(failures), n)),
        "median_time_s": round(float(np.median(times)), 4) if times else None,
        "failure_reasons": reasons,
        "failed_joints_at_limit_median": float(np.median([o.joints_at_limit for o in failures])) if failures else None,
        "failed_error_rel_median": float(np.median([o.error_m for o in failures]) / arm_length) if failures else None,
        "implicit_damping_share": implicit_share,
    }


def bench_reach(
    cfg: Config,
    *,
    controller: str = "jacobian",
    character: str | None = None,
    targets: int = 1000,
    protocol: str = "central",
    seed: int = 0,
    side: str = "right",
    learner: str | None = None,
    samples: Sequence[int] | None = None,
    models: str | None = None,
    progress: Callable[[Iterable], Iterable] | None = None,
) -> dict[str, Any]:
    """The paper's reaching benchmark with full dynamics (dsmc.md 6.1).

    Random reachable targets and random initial postures from ``protocol`` (one seed gives the same
    problems to every controller); success within ``track.reach.success_tol`` of the arm length before
    ``track.reach.time_limit_s``. The other arm holds its neutral posture. For ``dsmc``, one ``results``
    entry per map size in ``samples`` (maps learned once and cached), and the analytic baseline on
    the same problems as ``baseline``, the floor.
    """
    import dataclasses

    from pipeline.sim.character import Character
    from pipeline.sim.tasks import reach_problems

    t_all = time.perf_counter()
    task = cfg.track.reach
    name = character or cfg.character.name
    ch = Character.load(name, dt=cfg.track.dt, height_m=cfg.character.height_m)
    problems = reach_problems(ch, side, targets, protocol, seed)
    arm = ch.arms[side]
    out: dict[str, Any] = {
        "benchmark": "reach",
        "controller": controller,
        "character": name,
        "protocol": protocol,
        "seed": seed,
        "side": side,
        "arm_length_m": arm.length,
        "time_limit_s": task.time_limit_s,
    }
    if controller != "dsmc":
        ctl = _reach_controller(ch, cfg, _provider(cfg, controller))
        out["results"] = [_summarise(*_reach_once(ch, ctl, problems, side, task, progress), arm.length)]
    else:
        from pipeline.learn import load_or_learn

        learn_cfg = cfg.learn if learner is None else dataclasses.replace(cfg.learn, learner=learner)
        out["learner"] = learn_cfg.learner
        results = []
        for p in samples or [learn_cfg.samples]:
            lc = dataclasses.replace(learn_cfg, samples=int(p))
            model, info = load_or_learn(ch, lc, models_dir=models, progress=None)
            provider = _provider(dataclasses.replace(cfg, learn=lc), "dsmc", model)
            ctl = _reach_controller(ch, cfg, provider)
            entry = _summarise(*_reach_once(ch, ctl, problems, side, task, progress), arm.length)
            entry.update(
                samples=int(p),
                query_us_median=_query_us(model, ch, lc.side, eps=cfg.track.dsmc.search_eps),
                learn_seconds=info.get("original_learn_seconds", info.get("learn_seconds")),
                map_cached=bool(info.get("cached")),
                map_path=str(info.get("path")),
                low_confidence_ticks=provider.low_confidence,
                ticks=provider.queries,
            )
            results.append(entry)
        out["results"] = results
        ctl = _reach_controller(ch, cfg, _provider(cfg, "jacobian"))
        out["baseline"] = {"controller": "jacobian", **_summarise(
            *_reach_once(ch, ctl, problems, side, task, progress), arm.length)}
    out["machine"] = _machine()
    out["seconds"] = time.perf_counter() - t_all
    return out


def _query_us(model, ch, side: str, n: int = 300, eps: float = 0.0) -> float:
    """Median wall time (microseconds) of one ``predict_full`` query for both arms (a 2-row batch), with the
    controller's search ``eps`` (see ``track.dsmc.search_eps``; the controller itself asks the leaner
    ``predict_direction``, which ``dsmc bench map`` times)."""
    import numpy as np

    rng = np.random.default_rng(0)
    arm = ch.arms[side]
    times = []
    for _ in range(n):
        q = rng.uniform(arm.lower, arm.upper, size=(2, arm.n))
        d = rng.normal(size=(2, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        x = np.hstack((q, d))
        t0 = time.perf_counter()
        model.predict_full(x, eps=eps)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


def bare_stepping_seconds(ch, steps: int, clock: Callable[[], float] = time.process_time) -> float:
    """Seconds (``clock``) that ``steps`` bare physics steps of ``ch`` take: the same two DART calls the
    controllers make per step, with zero torque, from ``ch``'s neutral posture at rest (restarted there, so
    that the limp body never falls into a costlier contact state)."""
    import numpy as np

    zero = np.zeros(ch.n_dofs)
    fast = ch.fast
    ch.reset()
    t0 = clock()
    for _ in range(steps):
        fast.set_forces(zero)
        fast.step()
    return clock() - t0


BARE_STEPS = 2000
"""Physics steps per block of bare stepping that ``dsmc bench track`` times beside each capture's tracking."""
BARE_BLOCKS = 3
"""Blocks of bare stepping timed before the methods and as many after (their median is taken)."""


def bench_step(
    cfg: Config, *, character: str | None = None, steps: int = 20000, models: str | None = None
) -> dict[str, Any]:
    """Physics steps/s of the bare character, and the cost of control on top, in one run.

    Four loops step their own copy of the same character: ``bare`` (zero torque), ``pid`` (the PID
    holding the arms, ticks included but no target), ``jacobian`` and ``dsmc`` (the right hand tracking
    a target that moves on a 0.1 m circle at 0.5 Hz, a new via-point every 0.1 s). They run in
    interleaved blocks of process CPU time, so that other processes and slow drifts weigh on every
    loop alike. Each ``<loop>_overhead`` is the median over blocks of (its time / bare time) - 1.

    Each ``<controller>_kinematic_share`` is the median over blocks of (time in its kinematic ticks - time
    in the PID loop's ticks) / bare time, the ticks timed where they run (``Controller.tick_seconds``):
    what the kinematic loop (end-point reads, the map query or Jacobian, the step law, at ``kin_hz``)
    costs, with its caches as cold as the physics leaves them. ``<controller>_run_share`` is the median
    of (its whole time - pid time) / bare time: that cost, plus everything else that differs between the
    two runs; the physics itself costs more when an arm moves towards its joint limits (their constraints
    enter DART's solver), so this one also depends on how the controller moves the arm.
    The DSMC uses the map of the ``learn`` section (learned once and cached).
    """
    import numpy as np

    from pipeline.learn import load_or_learn
    from pipeline.sim.character import Character

    name = character or cfg.character.name
    base = Character.load(name, dt=cfg.track.dt, height_m=cfg.character.height_m)
    model, _ = load_or_learn(base, cfg.learn, models_dir=models)
    side = base.sides[-1]
    centre = base.end_point(side) + np.array([0.1, 0.0, 0.1])
    block = max(100, steps // 10)
    kin_every = cfg.track.kin_every

    bare_ch = base.clone()

    def bare() -> float:
        return bare_stepping_seconds(bare_ch, block)

    def controlled(kind: str | None):
        ch = base.clone()
        ctl = _reach_controller(ch, cfg, _provider(cfg, kind or "jacobian", model))
        ctl.reset(ch.positions().copy())
        k = 0

        def run() -> tuple[float, float]:
            nonlocal k
            ticks0 = ctl.tick_seconds
            t0 = time.process_time()
            for _ in range(block):
                if kind is not None and k % (10 * kin_every) == 0:
                    a = math.pi * k * cfg.track.dt  # 0.5 Hz
                    ctl.set_target(side, centre + 0.1 * np.array([0.0, math.cos(a), math.sin(a)]))
                ctl.step()
                k += 1
            return time.process_time() - t0, ctl.tick_seconds - ticks0

        return run

    runs = {"pid": controlled(None), "jacobian": controlled("jacobian"), "dsmc": controlled("dsmc")}
    t_bare: list[float] = []
    t_run: dict[str, list[float]] = {k: [] for k in runs}
    t_tick: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(10):
        t_bare.append(bare())
        for k, run in runs.items():
            whole, ticks = run()
            t_run[k].append(whole)
            t_tick[k].append(ticks)
    out: dict[str, Any] = {
        "benchmark": "step",
        "character": name,
        "dofs": base.n_dofs,
        "steps": steps,
        "kin_hz": 1.0 / (cfg.track.dt * kin_every),
        "bare_steps_per_s": block / statistics.median(t_bare),
    }
    for k, ts in t_run.items():
        out[f"{k}_steps_per_s"] = block / statistics.median(ts)
        out[f"{k}_overhead"] = statistics.median(c / b for b, c in zip(t_bare, ts, strict=True)) - 1.0
    for k in ("jacobian", "dsmc"):
        out[f"{k}_kinematic_share"] = statistics.median(
            (c - p) / b for b, c, p in zip(t_bare, t_tick[k], t_tick["pid"], strict=True)
        )
        out[f"{k}_run_share"] = statistics.median(
            (c - p) / b for b, c, p in zip(t_bare, t_run[k], t_run["pid"], strict=True)
        )
    out["learn"] = {"learner": cfg.learn.learner, "samples": cfg.learn.samples, "side": cfg.learn.side}
    out["timing"] = "process CPU time, 10 interleaved blocks, medians"
    out["machine"] = _machine()
    return out


def synthetic_samples(n: int, n_state: int, n_out: int | None = None, seed: int = 0) -> tuple[Any, Any, Any]:
    """Random map samples shaped like the DSMC's (the GRNN's benchmarks and tests): joints uniform in [-1, 1] rad,
    directions and outputs uniform on their unit spheres, gains uniform in [0.1, 0.7] m/rad.

    Returns:
        ``X (n, n_state + 3)``, ``Y (n, n_out)``, ``G (n,)``, float64; ``n_out`` defaults to ``n_state``.
    """
    import numpy as np

    rng = np.random.default_rng(seed)
    n_out = n_state if n_out is None else n_out
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    X = np.hstack([rng.uniform(-1.0, 1.0, (n, n_state)), d])
    Y = rng.normal(size=(n, n_out))
    Y /= np.linalg.norm(Y, axis=1, keepdims=True)
    return X, Y, rng.uniform(0.1, 0.7, n)


def benchmark_query(
    n_samples: int = 60_000, n_state: int = 7, n_neighbors: int = 40, n_queries: int = 2, repeats: int = 2000,
    seed: int = 0,
) -> dict[str, Any]:
    """Latency of ``GRNNRegressor.predict_full`` on ``n_queries`` rows (2: both arms) over a fitted synthetic map.

    Returns:
        ``median_us``, ``p99_us`` (per call, microseconds), ``kneighbors_median_us`` (the search alone),
        ``fit_s`` (one tree over all samples, seconds) and ``bytes_per_sample``, with the sizes.
    """
    import numpy as np

    from pipeline.grnn import GRNNRegressor

    X, Y, G = synthetic_samples(n_samples, n_state, seed=seed)
    Q, _, _ = synthetic_samples(n_queries * repeats, n_state, seed=seed + 1)
    est = GRNNRegressor(n_neighbors=n_neighbors)
    t0 = time.perf_counter()
    est.fit(X, Y, G)
    fit_s = time.perf_counter() - t0
    for i in range(min(50, repeats)):  # warm the caches
        est.predict_full(Q[i * n_queries : (i + 1) * n_queries])

    def timed(fn) -> np.ndarray:
        out = np.empty(repeats)
        for i in range(repeats):
            q = Q[i * n_queries : (i + 1) * n_queries]
            t = time.perf_counter()
            fn(q)
            out[i] = time.perf_counter() - t
        return out

    lat = timed(est.predict_full)
    knn = timed(est.kneighbors)
    return {
        "n_samples": n_samples,
        "n_state": n_state,
        "n_neighbors": n_neighbors,
        "rows": n_queries,
        "median_us": float(np.median(lat) * 1e6),
        "p99_us": float(np.percentile(lat, 99) * 1e6),
        "kneighbors_median_us": float(np.median(knn) * 1e6),
        "fit_s": fit_s,
        "bytes_per_sample": est.nbytes_per_sample(),
    }


def benchmark_insert(n_samples: int = 60_000, n_state: int = 7, chunk: int = 1, seed: int = 0) -> dict[str, Any]:
    """Throughput of growing a synthetic map from empty: ``insert`` per sample (``chunk=1``), or ``partial_fit``
    in chunks.

    Returns:
        ``points_per_s``, ``seconds``, ``rebuilds`` (of the kd-tree) and ``bytes_per_sample`` (before
        ``compact``), with the sizes.
    """
    from pipeline.grnn import GRNNRegressor

    X, Y, G = synthetic_samples(n_samples, n_state, seed=seed)
    est = GRNNRegressor()
    t0 = time.perf_counter()
    if chunk == 1:
        for i in range(n_samples):
            est.insert(X[i], Y[i], G[i])
    else:
        for s in range(0, n_samples, chunk):
            est.partial_fit(X[s : s + chunk], Y[s : s + chunk], G[s : s + chunk])
    dt = time.perf_counter() - t0
    return {
        "n_samples": n_samples,
        "n_state": n_state,
        "chunk": chunk,
        "seconds": dt,
        "points_per_s": n_samples / dt,
        "rebuilds": est.tree_.n_rebuilds,
        "bytes_per_sample": est.nbytes_per_sample(),
    }


def bench_map(
    cfg: Config, *, character: str | None = None, samples: int = 60000, queries: int = 2000,
    learn_samples: int = 10000, models: str | None = None,
) -> dict[str, Any]:
    """The learned map's costs on a real character: query latency, learning throughput, memory; and the
    GRNN's own on a synthetic map.

    * ``query``: one ``predict_full`` for both arms (a 2-row batch, as the controller asks it) over the
      cached naive map of ``samples`` samples, at random postures within the limits and random
      directions; median and p99 wall time over ``queries`` calls with the exact search, the kd-tree
      search alone, and the same with the controller's approximate search (``track.dsmc.search_eps``).
    * ``learn``: samples stored per second for each learner, learning ``learn_samples`` samples afresh
      (not cached); candidates per second too.
    * ``direction``: per search ``eps``, the controller's one-row query (its latency) and the alignment of
      its answer with the direction asked (see :func:`_direction_quality`): how much a faster, approximate
      search costs in pointing.
    * ``memory``: bytes per stored sample held in memory (arrays and index) and on disk (the ``.npz``).
    * ``synthetic``: the GRNN alone, on random samples (:func:`synthetic_samples`) of ``samples`` samples
      (what the index's tuning in pipeline.neighbours was measured with): ``query``, :func:`benchmark_query`
      for 6 and 7 joints (``queries`` calls each); ``insert``, :func:`benchmark_insert` one by one and in
      chunks of 256.
    """
    import dataclasses

    import numpy as np

    from pipeline.learn import learn_map, load_or_learn
    from pipeline.sim.character import Character

    name = character or cfg.character.name
    ch = Character.load(name, dt=cfg.track.dt, height_m=cfg.character.height_m)
    lc = dataclasses.replace(cfg.learn, learner="naive", samples=int(samples))
    model, info = load_or_learn(ch, lc, models_dir=models)
    arm = ch.arms[lc.side]
    rng = np.random.default_rng(0)
    q = rng.uniform(arm.lower, arm.upper, size=(queries, 2, arm.n))
    d = rng.normal(size=(queries, 2, 3))
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    X = np.concatenate((q, d), axis=2)
    for i in range(min(50, queries)):
        model.predict_full(X[i])

    def timed(fn) -> np.ndarray:
        t = np.empty(queries)
        for i in range(queries):
            t0 = time.perf_counter()
            fn(X[i])
            t[i] = time.perf_counter() - t0
        return t * 1e6

    eps = cfg.track.dsmc.search_eps
    lat, knn = timed(model.predict_full), timed(model.kneighbors)
    lat_eps = timed(lambda x: model.predict_full(x, eps=eps))
    out: dict[str, Any] = {
        "benchmark": "map",
        "character": name,
        "arm_dofs": arm.n,
        "query": {
            "samples": int(model.n_samples_),
            "n_neighbors": lc.n_neighbors,
            "rows": 2,
            "median_us": float(np.median(lat)),
            "p99_us": float(np.percentile(lat, 99)),
            "kneighbors_median_us": float(np.median(knn)),
            "search_eps": eps,
            "eps_median_us": float(np.median(lat_eps)),
            "eps_p99_us": float(np.percentile(lat_eps, 99)),
        },
        "learn": {},
        "direction": _direction_quality(model, ch, lc.side, X[:, 0], sorted({0.0, 0.5, 1.0, 2.0, eps})),
    }
    for learner in ("naive", "active"):
        c = dataclasses.replace(cfg.learn, learner=learner, samples=int(learn_samples))
        _, stats = learn_map(ch, c)
        out["learn"][learner] = {
            "samples": stats["samples"],
            "seconds": stats["seconds"],
            "samples_per_s": stats["samples_per_s"],
            "candidates_per_s": stats["candidates_per_s"],
        }
    out["memory"] = {
        "bytes_per_sample": model.nbytes_per_sample(),
        "file_bytes_per_sample": Path(info["path"]).stat().st_size / model.n_samples_,
    }
    out["synthetic"] = {
        "query": [benchmark_query(samples, n_state, lc.n_neighbors, repeats=queries) for n_state in (6, 7)],
        "insert": [benchmark_insert(samples, chunk=chunk) for chunk in (1, 256)],
    }
    out["machine"] = _machine()
    return out


def _direction_quality(model, ch, side: str, X, eps_values: Sequence[float]) -> list[dict[str, Any]]:
    """The controller's query (:meth:`GRNNRegressor.predict_direction`, one row) for each search ``eps``:
    its latency, and how well the answer points: the cosine between the end point's motion along the
    answer (the arm's Jacobian times it, a diagnostic only) and the direction asked, over the rows of
    ``X`` ``(Q, n_arm + 3)`` (random postures within the limits and random unit directions)."""
    import numpy as np

    arm = ch.arms[side]
    saved = ch.positions()[arm.dofs]
    J = []
    for x in X:
        ch.set_arm_positions(side, x[: arm.n])
        J.append(ch.jacobian(side))
    ch.set_arm_positions(side, saved)
    out = []
    for eps in eps_values:
        t = np.empty(len(X))
        cos = np.empty(len(X))
        for i, x in enumerate(X):
            t0 = time.perf_counter()
            y, _, _ = model.predict_direction(x[None], eps=eps)
            t[i] = time.perf_counter() - t0
            v = J[i] @ y[0]
            cos[i] = float(v @ x[arm.n :]) / max(float(np.linalg.norm(v)), 1e-12)
        out.append({
            "eps": float(eps),
            "median_us": float(np.median(t) * 1e6),
            "p99_us": float(np.percentile(t, 99) * 1e6),
            "alignment_mean": float(cos.mean()),
            "alignment_p05": float(np.percentile(cos, 5)),
        })
    return out


def bench_export(cfg: Config, inputs: Sequence[str], *, models: str | None = None) -> dict[str, Any]:
    """What the motion export adds to a capture's processing without video: per input, ``dsmc run``'s own
    stage timings (one process; the map loaded or learned first), ``export_s`` and its share of the rest."""
    import dataclasses
    import tempfile

    from pipeline.ingest import expand_inputs
    from pipeline.run import _folder_names, _Stages, run_capture

    cfg = dataclasses.replace(cfg, video=dataclasses.replace(cfg.video, enabled=False),
                              export=dataclasses.replace(cfg.export, enabled=True))
    st = _Stages(cfg, models)
    if "dsmc" in cfg.run.methods:
        st.model()
    files = expand_inputs(inputs)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for (path, _), name in zip(files, _folder_names(files), strict=True):
            m = run_capture(path, name, Path(tmp), st)
            timings = {k: v for k, v in (m.get("timings") or {}).items() if k != "learn_s"}
            export = float(timings.get("export_s", 0.0))
            rest = sum(timings.values()) - export
            results.append({"file": path.name, "status": m["status"], "duration_s": m.get("duration_s"),
                            "export_s": export, "other_stages_s": rest,
                            "export_share": export / rest if rest > 0 else None, "formats": list(cfg.export.formats)})
    return {"benchmark": "export", "character": st.character.name, "results": results, "machine": _machine()}


def bench_video(cfg: Config, inputs: Sequence[str], *, models: str | None = None) -> dict[str, Any]:
    """The video's cost per frame on one core: per input (tracked first, without video, in a temporary
    folder), the process CPU time per frame of drawing every frame alone (``draw_ms``, into one buffer as
    the video does), of drawing and encoding every file of ``video.formats`` (``total_ms``; ``encode_ms``
    the difference) and of drawing and encoding each file alone, less the drawing (``format_ms``: each
    includes the conversion to yuv420p, which the files share), all in CPU time summed over every thread
    (so, one core's work), with the files' sizes (MB) and the capture's duration."""
    import dataclasses
    import tempfile

    from pipeline.ingest import expand_inputs
    from pipeline.run import _folder_names, _Stages, run_capture
    from pipeline.viz.video import load_track, render_frame, render_video

    # The capture is tracked first, with neither video nor export (the video needs only track.npz).
    st = _Stages(dataclasses.replace(cfg, video=dataclasses.replace(cfg.video, enabled=False),
                                     export=dataclasses.replace(cfg.export, enabled=False)), models)
    if "dsmc" in cfg.run.methods:
        st.model()
    files = expand_inputs(inputs)
    results = []
    with tempfile.TemporaryDirectory(prefix="dsmc-bench-video-") as tmp:
        for (path, _), name in zip(files, _folder_names(files), strict=True):
            m = run_capture(path, name, Path(tmp), st)
            entry: dict[str, Any] = {"file": path.name, "status": m["status"], "duration_s": m.get("duration_s")}
            folder = Path(tmp) / name
            if m["status"] == "ok":
                data = load_track(folder)
                times = data.frame_times(cfg.video)
                n = len(times)
                buffer = render_frame(data, cfg.video, float(times[0]))  # the renderer's set-up, outside the timing
                c0 = time.process_time()
                for t in times:
                    render_frame(data, cfg.video, float(t), out=buffer)
                draw = time.process_time() - c0
                each = {}
                for f in cfg.video.formats:
                    c0 = time.process_time()
                    render_video(folder, dataclasses.replace(cfg.video, formats=(f,)))
                    each[f] = 1000 * (time.process_time() - c0 - draw) / n
                c0 = time.process_time()
                out = render_video(folder, cfg.video)
                total = time.process_time() - c0
                entry.update({"frames": n, "width": cfg.video.width, "height": cfg.video.height,
                              "formats": list(cfg.video.formats), "draw_ms": 1000 * draw / n,
                              "total_ms": 1000 * total / n, "encode_ms": 1000 * (total - draw) / n, "format_ms": each,
                              "mb": {f: p.stat().st_size / 1e6 for f, p in out.items()}})
            results.append(entry)
    return {"benchmark": "video", "results": results, "machine": _machine()}


def bench_track(cfg: Config, inputs: Sequence[str], *, models: str | None = None) -> dict[str, Any]:
    """Wall time of tracking whole captures, per method, on one core (one process, one thread).

    Per input: the capture's duration, the time spent preparing it (ingest, retarget, subsample), and
    per method the wall time of the simulation, its steps and real-time factor (simulated seconds per
    wall second). The learned map is loaded (or learned) once, before any timing.

    ``bare_real_time_factor`` is that of bare physics steps of the same character (zero torque): the median
    of :data:`BARE_BLOCKS` blocks of :data:`BARE_STEPS` steps timed before the methods and as many after.
    Each method's ``bare_ratio`` is its real-time factor over that one, both in process CPU time (this
    machine's wall-clock speed drifts by half between runs; CPU time drifts far less), so that it carries
    from machine to machine. The character follows the channels of ``track.follow``, as in ``dsmc run``.
    """
    from pipeline.ingest import expand_inputs
    from pipeline.learn import load_or_learn
    from pipeline.run import followed_body, prepare
    from pipeline.sim.character import Character
    from pipeline.track import track

    ch = Character.load(cfg.character.name, dt=cfg.track.dt, height_m=cfg.character.height_m)
    model, _ = load_or_learn(ch, cfg.learn, models_dir=models)
    results = []
    for path, _ in expand_inputs(inputs):
        t0 = time.perf_counter()
        pr = prepare(path, cfg, ch)
        entry: dict[str, Any] = {
            "file": path.name,
            "duration_s": pr.capture.duration_s,
            "targets": {s: int(sum(len(t) for t, _ in p.segments)) for s, p in pr.plans.items()},
            "prepare_s": time.perf_counter() - t0,
        }
        bare_ch = ch.clone()
        bare_s = [bare_stepping_seconds(bare_ch, BARE_STEPS) for _ in range(BARE_BLOCKS)]
        body = followed_body(pr.body, cfg.track.follow)
        for method in cfg.run.methods:
            provider = _provider(cfg, method, model)
            t0, c0 = time.perf_counter(), time.process_time()
            res = track(ch, provider, pr.plans, cfg, method, body=body,
                        fingers=pr.retargeted.fingers if "fingers" in cfg.track.follow else None)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            entry[method] = {
                "status": res.status, "wall_s": wall, "cpu_s": cpu, "steps": res.steps, "loop": res.loop,
                "plan_s": res.plan_seconds, "real_time_factor": res.steps * ch.dt / wall if wall > 0 else None,
            }
        # Bare stepping timed before and after the methods, so that a drift of the machine's speed weighs on both.
        bare_s += [bare_stepping_seconds(bare_ch, BARE_STEPS) for _ in range(BARE_BLOCKS)]
        bare_rtf = BARE_STEPS * ch.dt / statistics.median(bare_s)
        entry["bare_real_time_factor"] = bare_rtf
        for method in cfg.run.methods:
            m = entry[method]
            m["bare_ratio"] = m["steps"] * ch.dt / m["cpu_s"] / bare_rtf if m["cpu_s"] > 0 else None
        results.append(entry)
    return {"benchmark": "track", "character": ch.name, "results": results, "machine": _machine()}


def bench_batch(
    cfg: Config, inputs: Sequence[str], *, workers: Sequence[int] = (1, 2), executor: str = "local",
    models: str | None = None,
) -> dict[str, Any]:
    """Batch throughput: capture-seconds processed per wall-second with each worker count, on fresh
    output folders (``--force``), and the scaling efficiency against one worker (its speed-up over one
    worker, divided by the count). The map is learned before the first timing."""
    import tempfile

    from pipeline.batch import run_batch, scaling

    runs = []
    with tempfile.TemporaryDirectory(prefix="dsmc-bench-batch-") as tmp:
        for n in workers:
            t0 = time.perf_counter()
            res = run_batch(inputs, Path(tmp) / f"w{n}", cfg, jobs=n, executor=executor, force=True, models=models,
                            progress=False)
            wall = time.perf_counter() - t0
            cap_s = sum(float(r.get("duration_s") or 0.0) for r in res.rows if r["status"] == "ok")
            runs.append({
                "workers": n, "wall_s": wall, "captures": len(res.rows),
                "ok": sum(r["status"] == "ok" for r in res.rows), "capture_seconds": cap_s,
                "capture_seconds_per_wall_second": cap_s / wall if wall > 0 else None,
            })
    one = next((r for r in runs if r["workers"] == 1), None)
    for r in runs:
        r["scaling_efficiency"] = scaling(one["wall_s"], r["wall_s"], r["workers"]) if one else None
    return {"benchmark": "batch", "executor": executor, "video": cfg.video.enabled, "runs": runs, "machine": _machine()}
