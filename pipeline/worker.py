"""One capture of a batch, in its own process: ``python -m pipeline.worker JOB.json``, or forked from a warm
server, ``python -m pipeline.worker --serve CONFIG MODELS``.

The batch (``pipeline.batch``) runs every capture in a child process like this one, so that a crash
(a segfault in a native library), a runaway simulation or a capture over its time limit takes down
only that capture. The job file holds paths and the frozen config (as the resolved config file), never
objects: ``input``, ``name``, ``out_dir``, ``config`` (a config file path), ``models`` (the folder the
learned map was cached in before the fan-out), ``debug``, ``subject`` (the file's subject the capture is
of, or null), ``progress`` (a file this process writes its capture's duration into, once known, so that
the batch can set its time limit) and ``stderr`` (a file for the capture's error output, or null to keep
the process's own).

**The warm server** (Linux: ``os.fork``) pays a child's start-up once per batch worker instead of once per
capture: it imports the pipeline, builds the character and loads the learned map, then reads job file
paths on stdin, one a line, and for each forks a child that runs that capture and nothing else. It writes
the child's pid on stdout, then, once the child has ended, its exit code (negative: the signal that ended
it), and takes the next job; it ends when its stdin closes or after :data:`IDLE_S` without a job. The child is its own process group (``os.setsid``), so the batch can kill
it, and whatever it started, on its time limit; it dies with the server, and the server with the batch.
Every child starts from the same warm state: the server itself never runs a capture, so no capture can
leave anything behind for the next.

Exit status: 0 when the capture's ``metrics.json`` was written (whatever its status), 1 otherwise.
A server whose warm-up fails says so in one line and exits with status 2; the batch then starts each
capture afresh, which reports the error as its own.
"""

from __future__ import annotations

import json
import os
import select
import sys
from pathlib import Path

IDLE_S = 120.0
"""A warm server with no job for this long ends (a long-lived Dask worker would otherwise keep it)."""


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--serve":
        return serve(argv[1], argv[2] or None)
    from pipeline.config import load_config
    from pipeline.run import _Stages

    job = json.loads(Path(argv[0]).read_text())
    return _run(job, _Stages(load_config(job["config"]), job.get("models")))


def _run(job: dict, st) -> int:
    from pipeline.run import clean_temporaries, run_capture

    if job.get("stderr"):
        err = os.open(job["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(err, 2)
        os.close(err)
    out_dir = Path(job["out_dir"])
    clean_temporaries(out_dir / job["name"])
    st.progress_file = job.get("progress")
    m = run_capture(Path(job["input"]), job["name"], out_dir, st, debug=bool(job.get("debug")),
                    subject=job.get("subject"))
    print(json.dumps({"capture": m["capture"], "status": m["status"]}))
    return 0


def serve(config: str, models: str | None) -> int:
    """The warm server's loop (see the module docstring)."""
    from pipeline.batch import die_with_parent
    from pipeline.config import load_config
    from pipeline.run import _Stages, warm_up

    try:
        st = _Stages(load_config(config), models)
        warm_up(st)
    except Exception as exc:  # noqa: BLE001 - the batch starts the capture afresh, which reports it
        # One line, not a traceback: the capture's own child meets the same error and reports it properly.
        print(f"dsmc worker server: warm-up failed ({type(exc).__name__}: {exc}); starting captures afresh",
              file=sys.stderr)
        return 2
    protocol = os.fdopen(os.dup(1), "w", buffering=1)
    # What a capture prints must never reach the protocol: fd 1 is /dev/null from here on.
    devnull = os.open(os.devnull, os.O_RDWR)
    os.dup2(devnull, 1)
    while select.select([0], [], [], IDLE_S)[0]:
        job_file = sys.stdin.readline()
        if not job_file:
            break  # the batch closed its end
        job_file = job_file.strip()
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                os.setsid()
                die_with_parent()
                os.close(protocol.fileno())  # the server's end alone: its EOF must tell the batch it is gone
                os.dup2(devnull, 0)
                code = _run(json.loads(Path(job_file).read_text()), st)
            except BaseException:  # noqa: BLE001 - the child's end, reported through its exit code
                import traceback

                traceback.print_exc()
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        protocol.write(f"{pid}\n")
        _, status = os.waitpid(pid, 0)
        protocol.write(f"{os.waitstatus_to_exitcode(status)}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
