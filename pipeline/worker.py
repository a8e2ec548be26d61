"""One capture of a batch, in its own process: ``python -m pipeline.worker JOB.json``.

The batch (``pipeline.batch``) runs every capture in a child process like this one, so that a crash
(a segfault in a native library), a runaway simulation or a capture over its time limit takes down
only that capture. The job file holds paths and the frozen config (as the resolved config file), never
objects: ``input``, ``name``, ``out_dir``, ``config`` (a config file path), ``models`` (the folder the
learned map was cached in before the fan-out), ``debug``, ``subject`` (the file's subject the capture is
of, or null) and ``progress`` (a file this process writes
its capture's duration into, once known, so that the batch can set its time limit).

Exit status: 0 when the capture's ``metrics.json`` was written (whatever its status), 1 otherwise.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    job = json.loads(Path(argv[0]).read_text())
    from pipeline.config import load_config
    from pipeline.run import _Stages, clean_temporaries, run_capture

    cfg = load_config(job["config"])
    out_dir = Path(job["out_dir"])
    clean_temporaries(out_dir / job["name"])
    st = _Stages(cfg, job.get("models"))
    st.progress_file = job.get("progress")
    m = run_capture(Path(job["input"]), job["name"], out_dir, st, debug=bool(job.get("debug")),
                    subject=job.get("subject"))
    print(json.dumps({"capture": m["capture"], "status": m["status"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
