"""Joint-angle tables out: a CSV for any tool, and an OpenSim Storage (``.mot``) file that OpenSim's tools read."""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.canonical import write_bytes_atomic

#: Decimal places the exports print: angles to 1e-4 degrees or 1e-6 radians (6e-5 degrees), time to 0.1 µs.
#: Finer would be noise: track.npz keeps joint angles to 1e-7 rad (6e-6 degrees) and lengths to 0.1 µm.
DEGREE_PLACES, RADIAN_PLACES, SECOND_PLACES = 4, 6, 7


def length_places(scale: float) -> int:
    """Decimal places that print a length to 1 µm or finer in a unit of ``scale`` units per metre
    (m: 6, cm: 4, mm: 3, inch: 5)."""
    return max(0, math.ceil(6 - math.log10(scale) - 1e-9))


def format_rows(values: np.ndarray, places: int | Sequence[int], sep: str) -> str:
    """The rows of ``values`` ``(F, N)`` as text, a line per row (ending in a newline): column ``j``
    rounded to ``places[j]`` decimals (or ``places`` for all), in the fewest characters that read back as
    that rounding (``0``, ``12.5``, ``-3.1416``; never ``-0``)."""
    if not len(values):
        return ""
    values = np.asarray(values, dtype=np.float64)
    places = np.broadcast_to(np.asarray(places, dtype=int), (values.shape[1],))
    rounded = np.empty_like(values)
    for p in np.unique(places):
        cols = places == p
        rounded[:, cols] = np.round(values[:, cols], int(p))
    rounded += 0.0  # -0.0 + 0.0 is 0.0
    # %.15g prints a double rounded to at most 15 significant digits exactly as those digits, without
    # trailing zeros. One format string per row: a tenth of numpy's element-wise np.char.mod.
    line = sep.join(["%.15g"] * values.shape[1])
    return "\n".join(line % tuple(row) for row in rounded.tolist()) + "\n"


def _rows(times: np.ndarray, values: np.ndarray, places: Sequence[int], sep: str) -> str:
    return format_rows(np.column_stack([times, values]), [SECOND_PLACES, *places], sep)


def _check(times: np.ndarray, names: Sequence[str], values: np.ndarray, places: Sequence[int]) -> None:
    if values.shape != (len(times), len(names)) or len(places) != len(names):
        raise ValueError(f"values {values.shape} and {len(places)} decimal places do not match {len(times)} times "
                         f"and {len(names)} columns")
    if any(("," in n or "\t" in n or not n) for n in names):
        raise ValueError("column names must be non-empty and hold no comma or tab")


def write_angles_csv(path: str | Path, times: np.ndarray, names: Sequence[str], values: np.ndarray,
                     places: Sequence[int]) -> Path:
    """``time`` then one column per name: ``times`` ``(F,)`` s, ``values`` ``(F, N)`` (the caller's units),
    column ``j`` to ``places[j]`` decimals."""
    _check(times, names, values, places)
    text = ",".join(["time", *names]) + "\n" + _rows(times, values, places, ",")
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_mot(path: str | Path, times: np.ndarray, names: Sequence[str], values: np.ndarray,
              places: Sequence[int], *, in_degrees: bool = True, title: str = "coordinates") -> Path:
    """An OpenSim Storage file (version 1): ``title``, ``version=1``, ``nRows``, ``nColumns`` (time included),
    ``inDegrees``, ``endheader``, then a tab-separated table whose first column is ``time``; angles
    ``(F, N)`` in degrees where ``in_degrees`` (OpenSim's own motion files are), translations in metres;
    column ``j`` to ``places[j]`` decimals."""
    _check(times, names, values, places)
    buf = io.StringIO()
    buf.write(f"{title}\nversion=1\nnRows={len(times)}\nnColumns={len(names) + 1}\n")
    buf.write(f"inDegrees={'yes' if in_degrees else 'no'}\nendheader\n")
    buf.write("\t".join(["time", *names]) + "\n")
    buf.write(_rows(times, values, places, "\t"))
    return write_bytes_atomic(path, buf.getvalue().encode("utf-8"))
