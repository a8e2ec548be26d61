"""Stage 6, report: per capture its plots and video, the HTML report of a `dsmc run` folder, and the
comparison of two runs.

:func:`render_capture` draws a capture's plots and video from its ``track.npz`` (:class:`TrackRecord`);
:func:`rebuild_report` redraws every capture of a finished run (``dsmc report``). :func:`build_report` reads ``run.json`` (if any) and every ``<capture>/metrics.json`` and writes
``report.html`` (an index: a sortable table of every capture) and ``<capture>/index.html`` (one page
per capture: plots, video, metrics of the DSMC against the baseline, what each stage reported).
:func:`compare_runs` gives the differences B - A of two runs' metrics (and writes ``compare.html``);
:func:`format_comparison` is its plain-text table for the terminal.

The pages are self-contained: inline CSS and a little inline JS, no network, relative links only.
They are rendered with Jinja2 templates (``pipeline/templates/*.html``) with autoescaping on, since
capture names come from file names. Every file is written atomically.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any
from urllib.parse import quote

from pipeline.canonical import TrackRecord, write_bytes_atomic
from pipeline.config import Config, VideoConfig
from pipeline.errors import ConfigError, InputError

METHOD_ORDER = ("dsmc", "jacobian")
ARM_ORDER = ("left", "right")
# The plots drawn per capture, in the order a reader wants them; any other PNG follows alphabetically.
PLOT_ORDER = ("path3d.png", "projections.png", "speed.png", "error.png", "torques.png")
PLOT_CAPTIONS = {
    "path3d.png": "End-point paths in 3-D: captured, with its targets, and simulated by the DSMC and the baseline",
    "projections.png": "The same paths in the two most informative coordinate planes",
    "speed.png": "End-point speed against time, captured and simulated",
    "error.png": "Distance between the simulated and the captured end points against time",
    "torques.png": "Each arm joint's torque against time, per method, with its limit",
}
THUMBNAIL = "thumbnail.png"
VIDEOS = (("video.webm", "video/webm"), ("video.mp4", "video/mp4"))
# The metrics shown per method and arm in the index and in the terminal comparison.
MAIN_METRICS = ("rmse_lag_rel", "rmse_lag_m", "lag_s", "targets_reached")
# The index's further columns: per method and arm the posture, per method the whole body (label, unit).
INDEX_POSTURE = (("swivel_deg_median", "swivel", "° median"), ("hand_orientation_deg_median", "hand orient.", "° median"),
                 ("finger_deg_median", "fingers", "° median"))
INDEX_BODY = (("mpjpe_mm", "MPJPE", "mm"), ("torso_deg_median", "torso", "° median"),
              ("head_deg_median", "head", "° median"), ("penetration_max_mm", "penetration", "max mm"))
BODY = "body"
"""``results.<method>.body``: the whole body's metrics beside the arms (pipeline.metrics.BODY)."""
# Shown on a capture's page even where null everywhere (the capture lacks the channel: "—").
_POSTURE_KEYS = {"swivel_deg_median", "swivel_deg_rms", "hand_orientation_deg_median", "hand_orientation_deg_rms",
                 "landmark_error_mm", "landmark_error_capture_mm", "finger_deg_median"}
# Which way is better, for colouring differences: -1 lower is better, +1 higher is better.
_BETTER = {"rmse_m": -1, "rmse_lag_m": -1, "rmse_lag_rel": -1, "max_error_m": -1, "via_error_mean_m": -1,
           "via_error_max_m": -1, "dtw_m": -1, "frechet_m": -1, "torque_saturation_frac": -1,
           "targets_reached": 1, "targets_reached_frac": 1, "targets_within_1pct": 1, "speed_corr": 1,
           "swivel_deg_median": -1, "swivel_deg_rms": -1, "hand_orientation_deg_median": -1,
           "hand_orientation_deg_rms": -1, "landmark_error_mm": -1, "landmark_error_capture_mm": -1, "mpjpe_mm": -1,
           "mpjpe_capture_mm": -1, "torso_deg_median": -1,
           "head_deg_median": -1, "penetration_frames_frac": -1, "penetration_max_mm": -1, "finger_deg_median": -1}

_env = None


def render_capture(folder: Path, video: VideoConfig, *, record: TrackRecord | None = None,
                   timings: dict[str, float] | None = None, show_progress: bool = False) -> None:
    """Draw ``folder/plots/*.png`` and, where ``video.enabled``, the videos, from ``folder/track.npz`` (or
    ``record``, its content, already in memory). ``timings`` gets ``plots_s`` and ``video_s``; a frame
    progress bar shows with ``show_progress`` (a batch child has no terminal: the batch's bar shows)."""
    from pipeline.viz.plots import plot_capture
    from pipeline.viz.video import render_video

    record = record if record is not None else TrackRecord.load(folder)
    t = time.perf_counter()
    plot_capture(folder, record)
    if timings is not None:
        timings["plots_s"] = time.perf_counter() - t
    if not video.enabled:
        return
    t = time.perf_counter()
    if not show_progress:
        render_video(folder, video, record=record)
    else:
        from tqdm import tqdm

        bar = tqdm(desc=f"video {folder.name}", unit="frame", file=sys.stderr, leave=False, dynamic_ncols=True)

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        try:
            render_video(folder, video, progress=progress, record=record)
        finally:
            bar.close()
    if timings is not None:
        timings["video_s"] = time.perf_counter() - t


def rebuild_report(run_dir: str | Path, cfg: Config, *, videos: bool = True,
                   progress: Callable[[Iterable], Iterable] | None = None) -> Path:
    """`dsmc report DIR`: plots (and, with ``videos``, videos) of every capture folder holding a
    ``track.npz``, redrawn from the stored results without simulating again, then the HTML report."""
    import dataclasses

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ConfigError(str(run_dir), "no such results folder")
    folders = sorted(p.parent for p in run_dir.glob("*/track.npz"))
    video = cfg.video if videos else dataclasses.replace(cfg.video, enabled=False)
    bad: list[InputError] = []
    for folder in progress(folders) if progress else folders:
        try:
            render_capture(folder, video, show_progress=progress is not None)
        except InputError as exc:  # a damaged or tampered track.npz: that capture alone
            bad.append(exc)
    path = build_report(run_dir)
    if bad:
        raise InputError(bad[0].where, f"{bad[0].reason} ({len(bad)} of {len(folders)} capture(s) could not be "
                                       f"redrawn; {path.name} was rebuilt with the others)")
    return path


def _jinja():
    global _env
    if _env is None:
        import jinja2

        _env = jinja2.Environment(
            loader=jinja2.PackageLoader("pipeline", "templates"),
            autoescape=jinja2.select_autoescape(["html"], default_for_string=True, default=True),
            undefined=jinja2.StrictUndefined,
            trim_blocks=True,
            lstrip_blocks=True,
        )
    return _env


def _render(template: str, path: Path, **context: Any) -> Path:
    html = _jinja().get_template(template).render(**context)
    return write_bytes_atomic(path, html.encode("utf-8"))


# ---------------------------------------------------------------------------------------- reading


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _safe_name(name: Any) -> bool:
    """A capture name usable as one folder below the run (names come from file stems)."""
    return isinstance(name, str) and name not in ("", ".", "..") and "/" not in name and "\\" not in name \
        and "\0" not in name


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


def _load_run(run_dir: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """``run.json`` (``{}`` if absent or unreadable) and one metrics dict per capture, in run order.

    Captures are those listed in ``run.json`` and any other sub-folder holding a ``metrics.json``.
    A listed capture without a readable ``metrics.json`` keeps what ``run.json`` says of it.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(run_dir, "not a folder")
    manifest: dict[str, Any] = {}
    manifest_path = run_dir / "run.json"
    if manifest_path.is_file():
        try:
            doc = _read_json(manifest_path)
            manifest = doc if isinstance(doc, dict) else {}
        except (OSError, ValueError, UnicodeDecodeError):
            manifest = {}
    listed: list[dict[str, Any]] = [
        c for c in manifest.get("captures") or [] if isinstance(c, dict) and _safe_name(c.get("capture"))]
    names = list(dict.fromkeys(c["capture"] for c in listed))
    extra = sorted(p.parent.name for p in run_dir.glob("*/metrics.json") if p.is_file())
    names += [n for n in extra if n not in names and _safe_name(n)]
    by_name = {c["capture"]: c for c in listed}
    captures = []
    for name in names:
        path = run_dir / name / "metrics.json"
        m: dict[str, Any] | None = None
        if path.is_file():
            try:
                doc = _read_json(path)
                m = doc if isinstance(doc, dict) else None
                if m is None:
                    raise ValueError("not a JSON object")
            except (OSError, ValueError, UnicodeDecodeError) as exc:
                m = {"status": "failed", "error": f"{path}: unreadable metrics.json: {exc}"}
        if m is None:
            entry = by_name.get(name, {})
            m = {k: entry.get(k) for k in ("file", "status", "error", "seconds", "timings") if k in entry}
            m.setdefault("status", "failed")
            if not m.get("error") and m["status"] != "ok":
                m["error"] = "no metrics.json"
        m = dict(m)
        m["capture"] = name  # the folder is the truth: links must point at it
        if "seconds" not in m and isinstance(by_name.get(name, {}).get("seconds"), int | float):
            m["seconds"] = by_name[name]["seconds"]
        captures.append(m)
    return manifest, captures


def _flat(vals: Mapping[str, Any]) -> dict[str, Any]:
    """One group's metrics with a nested table of numbers (``landmark_error_mm``) as ``key.sub`` entries."""
    out: dict[str, Any] = {}
    for k, v in vals.items():
        if isinstance(v, dict):
            out.update({f"{k}.{sub}": x for sub, x in v.items() if _is_number(x) or x is None})
        else:
            out[k] = v
    return out


def _results(m: Mapping[str, Any]) -> dict[str, dict[str, dict[str, Any]]]:
    """``results.<method>.<arm>`` as nested dicts (nested tables flattened, :func:`_flat`), whatever was
    malformed dropped; the whole body's metrics (``results.<method>.body``) are :func:`_body_results`'."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    res = m.get("results")
    if not isinstance(res, dict):
        return out
    for method, arms in res.items():
        if isinstance(arms, dict):
            good = {arm: _flat(vals) for arm, vals in arms.items() if isinstance(vals, dict) and arm != BODY}
            if good:
                out[str(method)] = good
    return out


def _body_results(m: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """``results.<method>.body`` per method, whatever was malformed dropped."""
    res = m.get("results")
    if not isinstance(res, dict):
        return {}
    return {str(method): dict(arms[BODY]) for method, arms in res.items()
            if isinstance(arms, dict) and isinstance(arms.get(BODY), dict)}


def _ordered(keys: Iterable[str], order: tuple[str, ...]) -> list[str]:
    keys = list(dict.fromkeys(keys))
    return [k for k in order if k in keys] + sorted(k for k in keys if k not in order)


def _status(m: Mapping[str, Any]) -> str:
    s = m.get("status")
    return s if isinstance(s, str) and s else "unknown"


# ------------------------------------------------------------------------------------- formatting


def _unit(key: str) -> str:
    key = key.split(".")[0]  # a nested table's entry (landmark_error_mm.elbow) has its table's unit
    if key.endswith("_rel") or key.endswith("_frac"):
        return "%"
    if key.endswith("_m") or key.endswith("_mm"):
        return "mm"
    if "_deg" in key:
        return "°"
    if key.endswith("_s") or key == "seconds":
        return "s"
    if key.endswith("_hz"):
        return "Hz"
    if key.endswith("_mps"):
        return "m/s"
    if key.endswith("_nm"):
        return "N·m"
    return ""


def fmt_value(key: str, v: Any, *, signed: bool = False, unit: bool = True) -> str:
    """A metric value for people: metres in mm (``_mm`` values as they are), ``_rel``/``_frac`` in %, degrees
    and mm to 0.1, seconds to the ms; ``—`` for none."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if not isinstance(v, int | float):
        return str(v)
    u = _unit(key)
    sign = "+" if signed else ""
    if u == "%":
        text = f"{100 * v:{sign}.2f}"
    elif u == "mm":
        text = f"{(1 if key.split('.')[0].endswith('_mm') else 1000) * v:{sign}.1f}"
    elif u == "°":
        text = f"{v:{sign}.1f}"
    elif u == "s":
        text = f"{v:{sign}.3f}"
    elif isinstance(v, int):
        text = f"{v:{sign}d}"
    else:
        text = f"{v:{sign}.4g}"
    if signed and text.lstrip("+-").strip("0.") == "":  # +0.00 and -0.00 read as 0
        text = text.lstrip("+-")
    text = text.replace("-", "\u2212")
    return (f"{text}{u}" if u == "°" else f"{text} {u}") if unit and u else text


def _fact(key: str, v: Any) -> str:
    """A stage fact: like a metric, but plain numbers keep their own form."""
    if isinstance(v, list):
        return ", ".join(_fact(key, x) for x in v) if v else "—"
    if isinstance(v, dict):  # e.g. arm_length_m: {left, right}: the parent's unit where the child has none
        return ", ".join(f"{k}: {_fact(str(k) if _unit(str(k)) else key, x)}" for k, x in v.items()) if v else "—"
    if isinstance(v, float) and _unit(key) == "" and math.isfinite(v):
        return f"{v:.4g}"
    if isinstance(v, str):
        return v if v else "—"
    return fmt_value(key, v)


def _tone(key: str, diff: Any) -> str:
    """``better`` / ``worse`` / ``""`` for a difference (DSMC − baseline, or B − A)."""
    key = key.split(".")[0]
    if not _is_number(diff) or diff == 0 or key not in _BETTER:
        return ""
    return "better" if diff * _BETTER[key] > 0 else "worse"


def _sort_key(v: Any) -> str:
    return repr(float(v)) if _is_number(v) else ""


def _cell(key: str, v: Any, *, signed: bool = False) -> dict[str, str]:
    text = fmt_value(key, v, signed=signed, unit=False)
    shown_zero = text.lstrip("+\u2212").strip("0.") == ""  # a difference that rounds to 0 is no difference
    return {"text": text, "sort": _sort_key(v), "tone": _tone(key, v) if signed and not shown_zero else ""}


def _href(*parts: str) -> str:
    return "/".join(quote(p, safe="") for p in parts)


def _diff(a: Any, b: Any) -> Any:
    if _is_number(a) and _is_number(b):
        d = b - a
        return d if isinstance(d, int) else float(d)
    return None


# ----------------------------------------------------------------------------------------- report


def _plots(folder: Path) -> list[dict[str, str]]:
    plots = folder / "plots"
    if not plots.is_dir():
        return []
    files = {p.name for p in plots.iterdir() if p.is_file() and p.suffix.lower() == ".png" and p.name != THUMBNAIL}
    names = [n for n in PLOT_ORDER if n in files] + sorted(files - set(PLOT_ORDER))
    return [{"src": _href("plots", n), "caption": PLOT_CAPTIONS.get(n, Path(n).stem.replace("_", " ")), "name": n}
            for n in names]


def _videos(folder: Path) -> list[dict[str, str]]:
    return [{"src": _href(name), "type": mime} for name, mime in VIDEOS if (folder / name).is_file()]


_EXPORT_KINDS = {".bvh": "BVH (animation tools)", ".csv": "joint angles, CSV", ".mot": "joint angles, OpenSim .mot",
                 ".json": "what made it"}


def _exports(folder: Path) -> list[dict[str, str]]:
    """The motion export's files (``export/``), by method: name, link and what each is for."""
    out = folder / "export"
    if not out.is_dir():
        return []
    files = sorted(p for p in out.iterdir() if p.is_file() and p.suffix in _EXPORT_KINDS and not p.name.startswith("."))
    return [{"src": _href("export", p.name), "name": p.name, "kind": _EXPORT_KINDS[p.suffix]} for p in files]


def _methods_arms(captures: Iterable[Mapping[str, Any]]) -> tuple[list[str], list[str]]:
    methods: list[str] = []
    arms: list[str] = []
    for m in captures:
        for method, by_arm in _results(m).items():
            methods.append(method)
            arms.extend(by_arm)
    return _ordered(methods, METHOD_ORDER), _ordered(arms, ARM_ORDER)


_MAIN_LABELS = {"rmse_lag_rel": ("rmse lag", "% arm"), "rmse_lag_m": ("rmse lag", "mm"), "lag_s": ("lag", "s"),
                "targets_reached": ("reached", "/ targets")}


def _index_columns(methods: list[str], arms: list[str]) -> list[dict[str, Any]]:
    """The index's metric columns in order: per method, per arm the path and posture metrics, then the
    whole body's; each with its ``method``, ``group`` (an arm or ``body``), ``key``, ``label``, ``unit``
    and ``first`` (the first of its group)."""
    cols = []
    for method in methods:
        groups = [(arm, [(k, *_MAIN_LABELS[k]) for k in MAIN_METRICS] + list(INDEX_POSTURE)) for arm in arms]
        for group, keys in groups + [(BODY, list(INDEX_BODY))]:
            cols += [{"method": method, "group": group, "key": k, "label": label, "unit": unit, "first": i == 0}
                     for i, (k, label, unit) in enumerate(keys)]
    return cols


def _index_row(run_dir: Path, m: Mapping[str, Any], columns: list[dict[str, Any]]) -> dict[str, Any]:
    name = m["capture"]
    res = _results(m)
    body = _body_results(m)
    cells = []
    for col in columns:
        method, arm, key = col["method"], col["group"], col["key"]
        vals = body.get(method, {}) if arm == BODY else res.get(method, {}).get(arm, {})
        if key == "targets_reached":
            reached, total = vals.get("targets_reached"), vals.get("targets")
            frac = vals.get("targets_reached_frac")
            if not _is_number(frac) and _is_number(reached) and _is_number(total) and total > 0:
                frac = reached / total
            text = f"{reached}/{total}" if _is_number(reached) and _is_number(total) else "—"
            cells.append({"text": text, "sort": _sort_key(frac), "tone": "", "first": col["first"]})
        else:
            cells.append({**_cell(key, vals.get(key)), "first": col["first"]})
    thumb = run_dir / name / "plots" / THUMBNAIL
    status = _status(m)
    return {
        "name": name,
        "href": _href(name, "index.html"),
        "status": status,
        "badge": status if status in ("ok", "failed") else "other",
        "error": str(m.get("error") or ""),
        "file": str(m.get("file") or ""),
        "frames": _cell("frames", m.get("frames")),
        "duration": _cell("duration_s", m.get("duration_s")),
        "seconds": _cell("seconds", m.get("seconds")),
        "cells": cells,
        "thumbnail": _href(name, "plots", THUMBNAIL) if thumb.is_file() else "",
    }


def _run_facts(manifest: Mapping[str, Any], run_dir: Path) -> list[tuple[str, str]]:
    facts: list[tuple[str, str]] = [("run folder", str(run_dir))]
    if not manifest:
        facts.append(("run.json", "absent: captures found from their metrics.json"))
        return facts
    model = manifest.get("model") if isinstance(manifest.get("model"), dict) else {}
    sha = manifest.get("config_sha256")
    secs = manifest.get("seconds")
    facts += [
        ("code version", str(manifest.get("code_version") or "—")),
        ("config sha256", str(sha)[:12] if sha else "—"),
        ("character", str(manifest.get("character") or "—")),
        ("learned map", str(model.get("path") or "—") + (" (cached)" if model.get("cached") else "")),
        ("total time", f"{secs:.1f} s" if _is_number(secs) else "—"),
    ]
    return facts


def _metric_table(m: Mapping[str, Any]) -> dict[str, Any]:
    """Rows = numeric metric names; per arm, one column per method and the DSMC − baseline difference."""
    res = _results(m)
    methods = _ordered(res, METHOD_ORDER)
    arms = _ordered((a for by_arm in res.values() for a in by_arm), ARM_ORDER)
    keys: list[str] = []
    for method in methods:
        for vals in res[method].values():
            keys.extend(k for k, v in vals.items() if _is_number(v) or v is None)
    keys = list(dict.fromkeys(keys))
    # a key that is null everywhere is not a numeric metric, unless it is a posture metric the capture lacks
    keys = [k for k in keys if k.split(".")[0] in _POSTURE_KEYS
            or any(_is_number(res[me].get(a, {}).get(k)) for me in methods for a in arms)]
    pair = ("dsmc", "jacobian") if "dsmc" in methods and "jacobian" in methods else None
    rows = []
    for key in keys:
        cells = []
        for arm in arms:
            for method in methods:
                cells.append(_cell(key, res[method].get(arm, {}).get(key)))
            if pair:
                a = res[pair[1]].get(arm, {}).get(key)
                b = res[pair[0]].get(arm, {}).get(key)
                cells.append(_cell(key, _diff(a, b), signed=True))
        unit = _unit(key)
        rows.append({"key": key, "unit": unit, "cells": cells})
    return {"methods": methods, "arms": arms, "pair": pair, "rows": rows}


def _body_table(m: Mapping[str, Any]) -> dict[str, Any]:
    """The whole body's metrics: a row per metric (null shown as —), a column per method and the DSMC −
    baseline difference."""
    res = _body_results(m)
    methods = _ordered(res, METHOD_ORDER)
    keys = list(dict.fromkeys(k for me in methods for k, v in res[me].items() if _is_number(v) or v is None))
    pair = ("dsmc", "jacobian") if "dsmc" in methods and "jacobian" in methods else None
    rows = []
    for key in keys:
        cells = [_cell(key, res[me].get(key)) for me in methods]
        if pair:
            cells.append(_cell(key, _diff(res[pair[1]].get(key), res[pair[0]].get(key)), signed=True))
        rows.append({"key": key, "unit": _unit(key), "cells": cells})
    return {"methods": methods, "pair": pair, "rows": rows}


def _subsample_summary(segments: Any) -> dict[str, Any]:
    """One arm's per-segment sub-sampling stats, added up."""
    if isinstance(segments, dict):
        return segments
    segs = [s for s in segments if isinstance(s, dict)] if isinstance(segments, list) else []
    if not segs:
        return {}

    def nums(k):
        return [s[k] for s in segs if _is_number(s.get(k))]

    samples, targets = sum(nums("samples")), sum(nums("targets"))
    out: dict[str, Any] = {"segments": len(segs), "samples": samples, "targets": targets}
    if samples:
        out["compression_ratio"] = 1 - targets / samples
    for k, agg in (("max_error_m", max), ("tolerance_m", max), ("filter_rms_m", max), ("lowpass_hz", max),
                   ("seconds", sum)):
        if nums(k):
            out[k] = agg(nums(k))
    return out


def _fact_groups(m: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The retarget / subsample / simulation (and timing, landmark) facts as small definition lists."""
    groups = []

    def add(title: str, d: Any) -> None:
        if isinstance(d, dict) and d:
            groups.append({"title": title, "items": [(str(k), _fact(str(k), v)) for k, v in d.items()]})

    for section in ("retarget", "subsample", "simulation", "capture_movement"):
        d = m.get(section)
        if not isinstance(d, dict):
            continue
        for part in _ordered(d, ARM_ORDER if section != "simulation" else METHOD_ORDER):
            add(f"{section.replace('_', ' ')} · {part}",
                _subsample_summary(d[part]) if section == "subsample" else d[part])
    lm = m.get("landmarks")
    if isinstance(lm, dict):
        add("landmarks", {k: lm[k] for k in ("preset", "sides") if k in lm})
    add("timings", m.get("timings"))
    return groups


def _capture_facts(m: Mapping[str, Any]) -> list[tuple[str, str]]:
    facts = []
    for key, label in (("file", "file"), ("frames", "frames"), ("duration_s", "duration"), ("rate_hz", "rate"),
                       ("character", "character"), ("arm_length_m", "arm length"), ("seconds", "time taken"),
                       ("sha256", "sha256")):
        if key in m and m[key] not in (None, ""):
            facts.append((label, _fact(key, m[key])))
    return facts


def build_report(run_dir: Path) -> Path:
    """Write ``run_dir/report.html`` and ``run_dir/<capture>/index.html``; returns the report's path.

    Raises :class:`~pipeline.errors.InputError` if ``run_dir`` holds no capture results.
    """
    run_dir = Path(run_dir)
    manifest, captures = _load_run(run_dir)
    if not captures:
        raise InputError(run_dir, "holds no capture results (no run.json captures, no <capture>/metrics.json)")
    methods, arms = _methods_arms(captures)
    for m in captures:
        folder = run_dir / m["capture"]
        warnings = m.get("warnings") if isinstance(m.get("warnings"), list) else []
        _render(
            "capture.html", folder / "index.html",
            name=m["capture"], status=_status(m), badge=_status(m) if _status(m) in ("ok", "failed") else "other",
            error=str(m.get("error") or ""), traceback=str(m.get("traceback") or ""),
            facts=_capture_facts(m), plots=_plots(folder), videos=_videos(folder),
            exports=_exports(folder),
            table=_metric_table(m), body=_body_table(m), groups=_fact_groups(m), warnings=[str(w) for w in warnings],
        )
    columns = _index_columns(methods, arms)
    rows = [_index_row(run_dir, m, columns) for m in captures]
    n_ok = sum(r["status"] == "ok" for r in rows)
    groups = [{"method": c["method"], "group": c["group"], "span": sum(
        1 for d in columns if (d["method"], d["group"]) == (c["method"], c["group"]))} for c in columns if c["first"]]
    return _render(
        "index.html", run_dir / "report.html",
        facts=_run_facts(manifest, run_dir), rows=rows, methods=methods,
        method_spans=[(me, sum(1 for c in columns if c["method"] == me)) for me in methods],
        groups=groups, columns=columns,
        any_thumbnail=any(r["thumbnail"] for r in rows), n_ok=n_ok, n_failed=len(rows) - n_ok,
    )


# ------------------------------------------------------------------------------------- comparison


def compare_runs(dir_a: Path, dir_b: Path, out_html: Path | None = None) -> dict:
    """The differences B − A of two runs, per capture (by name), method, arm and numeric metric.

    Returns ``{"a", "b", "captures": {name: {"status": [a, b], "error": [a, b], "results":
    {method: {arm: {metric: {"a", "b", "diff"}}}}, "body": {method: {metric: ...}}}}, "only_a", "only_b"}``
    (nested tables as ``key.sub`` metrics; JSON-ready: a value that is
    missing or NaN in either run has ``diff`` None) and writes ``out_html`` (default ``dir_b/compare.html``).
    """
    dir_a, dir_b = Path(dir_a), Path(dir_b)
    _, caps_a = _load_run(dir_a)
    _, caps_b = _load_run(dir_b)
    for d, caps in ((dir_a, caps_a), (dir_b, caps_b)):
        if not caps:
            raise InputError(d, "holds no capture results (no run.json captures, no <capture>/metrics.json)")
    by_a = {m["capture"]: m for m in caps_a}
    by_b = {m["capture"]: m for m in caps_b}
    out: dict[str, Any] = {"a": str(dir_a), "b": str(dir_b), "captures": {},
                           "only_a": [n for n in by_a if n not in by_b],
                           "only_b": [n for n in by_b if n not in by_a]}
    for name in (n for n in by_a if n in by_b):
        ma, mb = by_a[name], by_b[name]
        ra, rb = _results(ma), _results(mb)
        results: dict[str, Any] = {}
        for method in _ordered((k for k in ra if k in rb), METHOD_ORDER):
            for arm in _ordered((k for k in ra[method] if k in rb[method]), ARM_ORDER):
                row = _diff_row(ra[method][arm], rb[method][arm])
                if row:
                    results.setdefault(method, {})[arm] = row
        ba, bb = _body_results(ma), _body_results(mb)
        body = {method: _diff_row(ba[method], bb[method]) for method in _ordered((k for k in ba if k in bb), METHOD_ORDER)}
        out["captures"][name] = {"status": [_status(ma), _status(mb)],
                                 "error": [str(ma.get("error") or ""), str(mb.get("error") or "")],
                                 "results": results, "body": {k: v for k, v in body.items() if v}}
    out_html = Path(out_html) if out_html is not None else dir_b / "compare.html"
    _write_compare_html(out, dir_b, out_html)
    return out


def _diff_row(va: Mapping[str, Any], vb: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Per metric of one group in both runs (a number or null in each, not null in both): ``a``, ``b``, ``diff``."""
    row = {}
    for key in va:
        a, b = va[key], vb.get(key, "missing")
        if b == "missing" or not (_is_number(a) or a is None) or not (_is_number(b) or b is None):
            continue
        if a is None and b is None:
            continue
        row[key] = {"a": a, "b": b, "diff": _diff(a, b)}
    return row


def _detail(title: str, vals: Mapping[str, Any]) -> dict[str, Any]:
    """One group's differences as the comparison page's detail table."""
    return {"title": title,
            "rows": [{"key": k, "unit": _unit(k), "a": fmt_value(k, v["a"], unit=False), "b": fmt_value(k, v["b"], unit=False),
                      "diff": _cell(k, v["diff"], signed=True)} for k, v in vals.items()]}


def _write_compare_html(cmp: Mapping[str, Any], dir_b: Path, out_html: Path) -> Path:
    base = out_html.resolve().parent
    rows = []
    details = []
    for name, c in cmp["captures"].items():
        page = dir_b / name / "index.html"
        href = ""
        if page.is_file():
            href = "/".join(quote(p, safe="") for p in Path(os.path.relpath(page.resolve(), base)).parts)
        sa, sb = c["status"]
        status = {"text": sa if sa == sb else f"{sa} → {sb}", "changed": sa != sb}
        if not c["results"]:
            rows.append({"name": name, "href": href, "status": status, "method": "", "arm": "", "cells": [],
                         "error": c["error"][1] if sb != "ok" else c["error"][0]})
        for method, by_arm in c["results"].items():
            for arm, vals in by_arm.items():
                cells = []
                for key in MAIN_METRICS:
                    v = vals.get(key)
                    if v is None:
                        cells += [{"text": "—", "sort": "", "tone": ""}, {"text": "—", "sort": "", "tone": ""}]
                        continue
                    cells.append({"text": f"{fmt_value(key, v['a'], unit=False)} → {fmt_value(key, v['b'])}",
                                  "sort": _sort_key(v["b"]), "tone": ""})
                    cells.append(_cell(key, v["diff"], signed=True))
                rows.append({"name": name, "href": href, "status": status, "method": method, "arm": arm,
                             "cells": cells, "error": ""})
                details.append(_detail(f"{name} · {method} · {arm}", vals))
        for method, vals in c.get("body", {}).items():
            details.append(_detail(f"{name} · {method} · whole body", vals))
    return _render(
        "compare.html", out_html, a=cmp["a"], b=cmp["b"], rows=rows, details=details,
        metrics=[("rmse_lag_rel", "rmse lag", "% arm"), ("rmse_lag_m", "rmse lag", "mm"), ("lag_s", "lag", "s"),
                 ("targets_reached", "reached", "")],
        only_a=cmp["only_a"], only_b=cmp["only_b"],
    )


def format_comparison(cmp: Mapping[str, Any]) -> str:
    """A plain-text table of :func:`compare_runs`'s result: one line per capture, method and arm."""
    lines = [f"A: {cmp['a']}", f"B: {cmp['b']}"]
    table: list[list[str]] = [["capture", "method", "arm", *(_label(k) for k in MAIN_METRICS), "status"]]
    for name, c in cmp["captures"].items():
        sa, sb = c["status"]
        status = sa if sa == sb else f"{sa} -> {sb}"
        if not c["results"]:
            table.append([name, "-", "-", *("-" for _ in MAIN_METRICS), status])
        for method, by_arm in c["results"].items():
            for arm, vals in by_arm.items():
                cols = []
                for key in MAIN_METRICS:
                    v = vals.get(key)
                    if v is None:
                        cols.append("-")
                        continue
                    a = fmt_value(key, v["a"], unit=False).replace("\u2212", "-").replace("—", "-")
                    b = fmt_value(key, v["b"], unit=False).replace("\u2212", "-").replace("—", "-")
                    d = fmt_value(key, v["diff"], signed=True, unit=False).replace("\u2212", "-").replace("—", "-")
                    cols.append(f"{a} -> {b} ({d})")
                table.append([name, method, arm, *cols, status])
    widths = [max(len(r[i]) for r in table) for i in range(len(table[0]))]
    lines += ["  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in table]
    for name, c in cmp["captures"].items():
        sa, sb = c["status"]
        if sa != sb:
            err = c["error"][1] if sb != "ok" else c["error"][0]
            lines.append(f"status changed: {name}: {sa} -> {sb}" + (f" ({err})" if err else ""))
    if cmp["only_a"]:
        lines.append("only in A: " + ", ".join(cmp["only_a"]))
    if cmp["only_b"]:
        lines.append("only in B: " + ", ".join(cmp["only_b"]))
    return "\n".join(lines) + "\n"


def _label(key: str) -> str:
    u = _unit(key)
    return f"{key} ({u})" if u else key
