"""Joint-angle tables out: a CSV for any tool, and an OpenSim Storage (``.mot``) file that OpenSim's tools read."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.canonical import write_bytes_atomic


def format_rows(values: np.ndarray, fmt: str, sep: str) -> str:
    """The rows of ``values`` ``(F, N)`` as text, each number by ``fmt``, a line per row (ending in a newline)."""
    if not len(values):
        return ""
    # One format string per row: formatting a row at once costs a tenth of numpy's element-wise np.char.mod.
    line = sep.join([fmt] * values.shape[1])
    return "\n".join(line % tuple(row) for row in values.tolist()) + "\n"


def _rows(times: np.ndarray, values: np.ndarray, sep: str) -> str:
    return format_rows(np.column_stack([times, values]), "%.9g", sep)


def _check(times: np.ndarray, names: Sequence[str], values: np.ndarray) -> None:
    if values.shape != (len(times), len(names)):
        raise ValueError(f"values {values.shape} do not match {len(times)} times and {len(names)} columns")
    if any(("," in n or "\t" in n or not n) for n in names):
        raise ValueError("column names must be non-empty and hold no comma or tab")


def write_angles_csv(path: str | Path, times: np.ndarray, names: Sequence[str], values: np.ndarray) -> Path:
    """``time`` then one column per name: ``times`` ``(F,)`` s, ``values`` ``(F, N)`` (the caller's units)."""
    _check(times, names, values)
    text = ",".join(["time", *names]) + "\n" + _rows(times, values, ",")
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_mot(path: str | Path, times: np.ndarray, names: Sequence[str], values: np.ndarray, *,
              in_degrees: bool = True, title: str = "coordinates") -> Path:
    """An OpenSim Storage file (version 1): ``title``, ``version=1``, ``nRows``, ``nColumns`` (time included),
    ``inDegrees``, ``endheader``, then a tab-separated table whose first column is ``time``; angles
    ``(F, N)`` in degrees where ``in_degrees`` (OpenSim's own motion files are), translations in metres."""
    _check(times, names, values)
    buf = io.StringIO()
    buf.write(f"{title}\nversion=1\nnRows={len(times)}\nnColumns={len(names) + 1}\n")
    buf.write(f"inDegrees={'yes' if in_degrees else 'no'}\nendheader\n")
    buf.write("\t".join(["time", *names]) + "\n")
    buf.write(_rows(times, values, "\t"))
    return write_bytes_atomic(path, buf.getvalue().encode("utf-8"))
