"""`dsmc run` over many captures: local processes or a Dask cluster, resumable, each capture isolated.

The only module that imports dask. Every capture runs in a child process (``pipeline.worker``) that
carries paths and the frozen config, and loads the learned map from the cache the parent filled
before the fan-out; where the platform can fork, each batch worker keeps a warm server that has done
that once and forks a fresh child per capture (:func:`pipeline.worker.serve`), so a capture does not
pay the interpreter's, the libraries' and the map's start-up (about 2.5 CPU-seconds). A child that crashes, or runs past its time limit (``run.time_limit_factor`` x
the capture's duration + ``run.time_limit_base_s``), is killed and its capture recorded as failed;
the others go on. A file with several performers is one job per performer. Each capture's
``metrics.json`` is written last and records the input's sha256 (and subject), the resolved config's
sha256 and the code version, so a rerun skips the captures whose outputs are
up to date (``--force`` redoes them) and redoes the rest; every file is written atomically, so a run
killed at any moment leaves no damaged output. The children run single-threaded numerics, so the
results do not depend on the executor.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.config import Config
from pipeline.errors import UsageError

EXECUTORS = ("local", "dask")
_POLL_S = 0.1
_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


@dataclass
class Job:
    """One capture to run: where it comes from and goes, and how its child process is told."""

    input: str
    name: str
    out_dir: str
    config: str
    models: str | None
    debug: bool
    time_limit_factor: float
    time_limit_base_s: float
    workdir: str
    subject: str | None = None  # the file's subject this capture is of, where it holds several

    def files(self) -> tuple[Path, Path]:
        base = Path(self.workdir) / self.name
        return base.with_suffix(".job.json"), base.with_suffix(".progress.json")


def run_job(job: Job) -> dict[str, Any]:
    """Run one capture in a child process and return its ``metrics.json`` dict (a failure dict when the
    child crashed or ran out of time). Runs in the parent (local executor) or on a Dask worker. The child
    is forked from a warm server (:func:`pipeline.worker.serve`) where the platform can fork, else started
    afresh."""
    job_file, progress = job.files()
    progress.unlink(missing_ok=True)
    # The child's stderr goes to a file, not a pipe: a chatty child must never block on a full pipe.
    err_file = job_file.with_suffix(".stderr")
    err_file.unlink(missing_ok=True)
    job_file.write_text(json.dumps({
        "input": job.input, "name": job.name, "out_dir": job.out_dir, "config": job.config, "models": job.models,
        "debug": job.debug, "progress": str(progress), "subject": job.subject,
        "stderr": None if job.debug else str(err_file),
    }))
    t_start = time.monotonic()
    child = _SERVERS.start(job, job_file) if hasattr(os, "fork") else _Spawned(job_file)
    # The time limit is the capture's own: a server's warm-up before its first fork does not count.
    t0 = time.monotonic()
    limit = job.time_limit_base_s + job.time_limit_factor * 60.0  # until the duration is known
    known = False
    reason = ""
    code = child.wait(_POLL_S)
    while code is None:
        if not known and progress.exists():
            try:
                duration = float(json.loads(progress.read_text())["duration_s"])
                limit, known = job.time_limit_base_s + job.time_limit_factor * duration, True
            except (OSError, ValueError, KeyError):
                pass
        if time.monotonic() - t0 > limit:
            child.kill()
            reason = f"over its time limit of {limit:.0f} s ({job.time_limit_factor:g} x its duration + {job.time_limit_base_s:g} s)"
            break
        code = child.wait(_POLL_S)
    stderr = err_file.read_bytes()[-4096:].decode(errors="replace") if err_file.exists() else ""
    seconds = time.monotonic() - t_start
    metrics_path = Path(job.out_dir) / job.name / "metrics.json"
    if not reason and code == 0 and metrics_path.exists():
        m = json.loads(metrics_path.read_text())
        m["seconds"] = seconds
        return m
    if not reason:
        if code == _LOST:
            reason = "its worker server ended before the capture did"
        else:
            reason = f"crashed ({signal.Signals(-code).name})" if code < 0 else f"worker exited with status {code}"
        tail = [ln for ln in stderr.strip().splitlines() if ln.strip()][-1:]
        if tail:
            reason += f": {tail[0][:300]}"
    from pipeline.provenance import readable_sha256
    from pipeline.run import write_metrics

    m = {"capture": job.name, "file": job.input, **({} if job.subject is None else {"subject": job.subject}),
         "status": "failed", "error": f"{job.input}: {reason}", "seconds": seconds, "sha256": readable_sha256(job.input)}
    write_metrics(Path(job.out_dir) / job.name, m)
    return m


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    for k in _THREAD_ENV:
        env[k] = "1"  # the same numerics wherever the capture runs
    return env


_WARM_UP_S = 600.0
"""The longest a warm server may take to start (imports, the character, loading the map) and fork a job."""

_LOST = 10**6
"""The exit code :meth:`_Server.wait` reports when the server itself is gone (no child's code is this)."""


class _Spawned:
    """A capture's child started afresh (``python -m pipeline.worker JOB``): where the platform cannot fork."""

    def __init__(self, job_file: Path):
        # The job's own stderr file is opened by the child (pipeline.worker), as a forked one does.
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "pipeline.worker", str(job_file)], env=_child_env(), stdout=subprocess.DEVNULL,
            stderr=None, start_new_session=True, preexec_fn=die_with_parent,
        )

    def wait(self, timeout: float) -> int | None:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def kill(self) -> None:
        _kill(self.proc)


class _Server:
    """A warm worker server (:func:`pipeline.worker.serve`) and the one capture it runs at a time."""

    def __init__(self, config: str, models: str | None):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "pipeline.worker", "--serve", config, models or ""], env=_child_env(),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None, start_new_session=True,
            preexec_fn=die_with_parent,
        )
        self._buf = b""
        self.pid: int | None = None

    def _line(self, timeout: float | None) -> str | None:
        """The server's next line, None if none came within ``timeout`` s; "" once it is gone."""
        import select

        fd = self.proc.stdout.fileno()
        deadline = None if timeout is None else time.monotonic() + timeout
        while b"\n" not in self._buf:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not select.select([fd], [], [], left)[0]:
                return None
            chunk = os.read(fd, 4096)
            if not chunk:
                return ""
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return line.decode()

    def start(self, job_file: Path) -> bool:
        """Hand the server a job; False where it is gone."""
        try:
            self.proc.stdin.write(f"{job_file}\n".encode())
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            return False
        line = self._line(_WARM_UP_S)
        if line is None:  # stuck before its first fork: no capture of it can run
            _kill(self.proc)
        self.pid = int(line) if line else None
        return self.pid is not None

    def wait(self, timeout: float) -> int | None:
        line = self._line(timeout)
        if line is None:
            return None
        self.pid = None
        return int(line) if line else _LOST

    def kill(self) -> None:
        if self.pid is not None:
            try:
                os.killpg(self.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            _kill(self.proc)


class _Servers:
    """The idle warm servers of this process, per (config file, its contents, models folder): each batch
    worker thread (local executor) or Dask worker takes one, runs a capture, and gives it back."""

    def __init__(self):
        import threading

        self._lock = threading.Lock()
        self._idle: dict[tuple[str, str, str | None], list[_Server]] = {}

    def start(self, job: Job, job_file: Path) -> _Lease | _Spawned:
        import hashlib

        key = (job.config, hashlib.sha256(Path(job.config).read_bytes()).hexdigest(), job.models)
        with self._lock:
            idle = self._idle.setdefault(key, [])
            server = idle.pop() if idle else None
        # An idle server may have just ended (its idle limit): then one fresh server, which cannot have.
        if server is not None and server.alive() and server.start(job_file):
            return _Lease(self, key, server)
        server = _Server(job.config, job.models)
        if server.start(job_file):
            return _Lease(self, key, server)
        # A fresh server that cannot start (its warm-up failed or hung): this capture's child starts afresh,
        # so it runs, or fails with its own error, as it would without servers.
        server.close()
        return _Spawned(job_file)

    def give_back(self, key: tuple[str, str, str | None], server: _Server) -> None:
        with self._lock:
            self._idle.setdefault(key, []).append(server)

    def close(self) -> None:
        """End every idle server (a batch's end; a server also ends with the thread that started it)."""
        with self._lock:
            servers = [s for idle in self._idle.values() for s in idle]
            self._idle.clear()
        for s in servers:
            s.close()


class _Lease:
    """One capture's child on a leased server: ``wait`` and ``kill`` as a spawned child's; the server goes
    back to the pool once the child has ended, or is dropped where it is gone."""

    def __init__(self, pool: _Servers, key: tuple[str, str, str | None], server: _Server):
        self.pool, self.key, self.server, self.lost = pool, key, server, False

    def wait(self, timeout: float) -> int | None:
        if self.lost:
            return _LOST
        code = self.server.wait(timeout)
        if code == _LOST:
            self.lost = True
            self.server.close()
        elif code is not None:
            self.pool.give_back(self.key, self.server)
        return code

    def kill(self) -> None:
        if self.lost:
            return
        self.server.kill()
        # The server reports the killed child's end; then it is free again.
        while self.wait(_POLL_S) is None:
            pass


_SERVERS = _Servers()


def die_with_parent() -> None:
    """Linux: a child dies with the process that started it, so a killed batch leaves no orphans.

    The signal fires when the *thread* that started the child ends; :func:`run_job` waits for its
    child in that thread, so this never cuts a capture short."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _kill(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    proc.wait()


# ---------------------------------------------------------------------------------------------
# Planning: what is up to date
# ---------------------------------------------------------------------------------------------


def up_to_date(folder: Path, input_path: Path, cfg: Config, subject: str | None = None) -> dict[str, Any] | None:
    """The capture's stored ``metrics.json`` when its outputs are complete and were made from these
    input bytes, for this subject of the file (``subject``, else ``landmarks.subject``), with this config
    and this code version; else None."""
    from pipeline import provenance

    try:
        m = json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(m, dict) or m.get("status") != "ok" or "provenance" not in m:
        return None
    if m["provenance"] != provenance.record(input_path, cfg, subject=subject or cfg.landmarks.subject):
        return None
    needed = ["track.npz", "track.mcap", "targets.json", "plots/thumbnail.png"]
    if cfg.video.enabled:
        needed += [f"video.{f}" for f in cfg.video.formats]
    if cfg.export.enabled:
        from pipeline.export.motion import files_of

        needed += [f"export/{n}" for m in cfg.run.methods for n in files_of(m, cfg.export.formats).values()]
    return m if all((folder / n).is_file() for n in needed) else None


# ---------------------------------------------------------------------------------------------
# The batch
# ---------------------------------------------------------------------------------------------


@dataclass
class BatchResult:
    rows: list[dict[str, Any]]
    seconds: float
    skipped: int = 0
    stage_seconds: dict[str, float] = field(default_factory=dict)


def run_batch(
    inputs: Sequence[str],
    out_dir: str | Path,
    cfg: Config,
    *,
    jobs: int | None = None,
    executor: str = "local",
    scheduler: str | None = None,
    force: bool = False,
    models: str | Path | None = None,
    debug: bool = False,
    progress: bool = True,
    log_json: str | Path | None = None,
) -> BatchResult:
    """Run every input (see the module docstring); returns the per-capture rows in input order."""
    from pipeline.ingest import expand_inputs, expand_subjects
    from pipeline.run import (
        _folder_names,
        _Stages,
        check_out_dir,
        clean_temporaries,
        write_manifest,
        write_summary,
    )

    if executor not in EXECUTORS:
        raise UsageError("--executor", f"must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if scheduler and executor != "dask":
        raise UsageError("--scheduler", "applies to --executor dask")
    n_jobs = jobs if jobs is not None else (os.cpu_count() or 1)
    if n_jobs < 1:
        raise UsageError("--jobs", f"must be at least 1, got {n_jobs}")
    if Path(out_dir).exists() and not Path(out_dir).is_dir():
        raise UsageError("--out", f"{out_dir} exists and is not a folder")
    # A file with several performers is one capture per performer (read here to find them).
    durations: dict[Path, float] = {}
    files = expand_subjects(expand_inputs(inputs), cfg, durations)
    names = _folder_names([(f, r) for f, r, _ in files], [s for _, _, s in files])
    out = check_out_dir(Path(out_dir).resolve())
    # What a killed run left half-written here (its summary, manifest or report's hidden temporaries).
    clean_temporaries(out)
    t_all = time.perf_counter()
    log = _Log(log_json)

    # The map is learned (or found in the cache) once, here, before the fan-out.
    st = _Stages(cfg, models)
    if "dsmc" in cfg.run.methods:
        st.model()
    models_dir = str(Path(st.learn_info["path"]).parent) if st.learn_info else (str(models) if models else None)

    work = out / ".dsmc"
    work.mkdir(exist_ok=True)
    cfg_file = work / "config.json"
    from pipeline.canonical import write_bytes_atomic

    write_bytes_atomic(cfg_file, json.dumps(cfg.to_json(), indent=1).encode())

    rows: dict[int, dict[str, Any]] = {}
    todo: list[tuple[int, Job]] = []
    for i, ((path, _, subject), name) in enumerate(zip(files, names, strict=True)):
        done = None if force else up_to_date(out / name, path, cfg, subject)
        if done is not None:
            done["skipped"] = True
            rows[i] = done
            log.event("skipped", done)
            continue
        todo.append((i, Job(str(path.resolve()), name, str(out), str(cfg_file), models_dir, debug,
                            cfg.run.time_limit_factor, cfg.run.time_limit_base_s, str(work), subject)))

    # The longest captures first (their tracking time is about proportional to their duration, to
    # run.max_duration_s): the last capture to start is then a short one, and the workers end together.
    limit = cfg.run.max_duration_s if cfg.run.max_duration_s is not None else math.inf
    todo.sort(key=lambda item: -min(durations.get(files[item[0]][0], 0.0), limit))
    bar = _Bar(len(files), len(rows), progress)

    def finished(i: int, m: dict[str, Any]) -> None:
        rows[i] = m
        bar.done(m["status"] != "ok")
        log.event("done" if m["status"] == "ok" else "failed", m)
        ordered = [rows[k] for k in sorted(rows)]
        # Rewritten after every capture, so an interrupted batch still says what it did.
        write_summary(out, ordered)
        write_manifest(out, cfg, ordered, st, time.perf_counter() - t_all)

    for _, job in todo:
        log.event("queued", {"capture": job.name, "file": job.input})
    if todo:
        try:
            if executor == "local":
                _run_local(todo, n_jobs, finished, bar)
            else:
                _run_dask(todo, n_jobs, scheduler, finished, bar)
        finally:
            _SERVERS.close()
    bar.close()
    ordered = [rows[k] for k in sorted(rows)]
    write_summary(out, ordered)
    write_manifest(out, cfg, ordered, st, time.perf_counter() - t_all)
    from pipeline.report import build_report

    build_report(out)
    stages: dict[str, float] = {}
    for r in ordered:
        if r.get("skipped"):
            continue
        for k, v in (r.get("timings") or {}).items():
            stages[k.removesuffix("_s")] = stages.get(k.removesuffix("_s"), 0.0) + float(v)
    log.close()
    return BatchResult(ordered, time.perf_counter() - t_all, sum(bool(r.get("skipped")) for r in ordered), stages)


def _run_local(todo: list[tuple[int, Job]], n_jobs: int, finished: Callable, bar: _Bar) -> None:
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

    # Threads only wait on the children; each capture's work is in its own process.
    with ThreadPoolExecutor(max_workers=n_jobs) as pool:
        pending = {}
        queue = list(todo)
        while queue or pending:
            while queue and len(pending) < n_jobs:
                i, job = queue.pop(0)
                pending[pool.submit(run_job, job)] = i
                bar.running(len(pending))
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                i = pending.pop(f)
                finished(i, f.result())
            bar.running(len(pending))


def _run_dask(todo: list[tuple[int, Job]], n_jobs: int, scheduler: str | None, finished: Callable, bar: _Bar) -> None:
    import logging

    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise UsageError("--executor", "dask is not installed: pip install 'dsmc-pipeline[dask]'") from None

    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = LocalCluster(n_workers=n_jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, silence_logs=logging.ERROR)
        client = Client(cluster)
    try:
        futures = {client.submit(run_job, job, pure=False, key=f"dsmc-{job.name}-{i}"): i for i, job in todo}
        bar.running(min(len(futures), n_jobs))
        left = len(futures)
        for f in as_completed(futures):
            finished(futures[f], f.result())
            left -= 1
            bar.running(min(left, n_jobs))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


class _Bar:
    """One overall progress bar: done, failed, running, ETA."""

    def __init__(self, total: int, already: int, enabled: bool):
        self.failed = 0
        self.n_running = 0
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=already, desc="run", unit="capture", file=sys.stderr,
                            dynamic_ncols=True, disable=None)
            self._post()

    def _post(self) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(f"failed {self.failed}, running {self.n_running}")

    def running(self, n: int) -> None:
        self.n_running = n
        self._post()

    def done(self, failed: bool) -> None:
        self.failed += int(failed)
        if self.bar is not None:
            self.bar.update(1)
        self._post()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class _Log:
    """``--log-json FILE``: one JSON object per line and event (queued, skipped, done, failed)."""

    def __init__(self, path: str | Path | None):
        self.fh = open(path, "a", buffering=1) if path else None  # noqa: SIM115 - open for the batch's life

    def event(self, kind: str, m: dict[str, Any]) -> None:
        if self.fh is None:
            return
        rec = {"time": time.time(), "event": kind, "capture": m.get("capture"), "file": m.get("file"),
               "status": m.get("status"), "error": m.get("error") or None, "seconds": m.get("seconds")}
        self.fh.write(json.dumps({k: v for k, v in rec.items() if v is not None or k == "error"}) + "\n")

    def close(self) -> None:
        if self.fh is not None:
            self.fh.close()


def scaling(seconds_1: float, seconds_n: float, n: int) -> float:
    """Scaling efficiency of ``n`` workers: the speed-up over one worker, divided by ``n``."""
    return (seconds_1 / seconds_n) / n if seconds_n > 0 else math.nan
