"""Benchmark figures: the reaching failure rate against the map size, with the analytic floor."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pipeline.canonical import TrackRecord, write_atomic


def save_png(fig: Any, path: Path) -> Path:
    """Write ``fig`` atomically as a 256-colour (palette) PNG: a third of the size of matplotlib's RGBA one.

    Our figures are lines, dots and text on white: a few thousand distinct colours, nearly all of them the
    anti-aliased edges of a dozen. Pillow's maximum-coverage quantiser keeps each pixel within 20 levels
    of the RGBA drawing (0.4-2.4 on average, white stays white; its fast octree greys the white and the
    3-D panes); without dithering, so flat areas stay flat. Opaque: the figures are drawn on white.
    """
    import io

    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    buf.seek(0)
    with Image.open(buf) as im:
        palette = im.convert("RGB").quantize(256, method=Image.Quantize.MAXCOVERAGE, dither=Image.Dither.NONE)
    return write_atomic(path, lambda fh: palette.save(fh, format="PNG"))


def plot_reach(results: Mapping[str, Any] | Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Failure rate (%) against map size p (log axis) with Wilson 95% intervals, one line per
    learner, and the analytic baseline as a shaded floor (the paper's Figure 3, dsmc.md 6.1).

    ``results`` is one ``dsmc bench reach`` result or several (e.g. the naive and the active
    learner on the same problems). A Jacobian-only result draws just the floor.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [results] if isinstance(results, Mapping) else list(results)
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    floor = None
    ticks: set[int] = set()
    for run in runs:
        entries = [e for e in run["results"] if "samples" in e]
        if run.get("baseline"):
            floor = run["baseline"]
        elif run.get("controller") == "jacobian" and run["results"]:
            floor = run["results"][0]
        if not entries:
            continue
        xs = [e["samples"] for e in entries]
        ticks.update(xs)
        ys = [100 * e["failure_rate"] for e in entries]
        lo = [100 * (e["failure_rate"] - e["ci95"][0]) for e in entries]
        hi = [100 * (e["ci95"][1] - e["failure_rate"]) for e in entries]
        ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=f"DSMC, {run.get('learner', '?')} learner")
    if floor is not None:
        f = 100 * floor["failure_rate"]
        ax.axhline(f, color="k", lw=1, ls="--", label=f"analytic Jacobian baseline ({f:.1f}%)")
        ax.axhspan(100 * floor["ci95"][0], 100 * floor["ci95"][1], color="k", alpha=0.08)
    ax.set_xscale("log")
    if ticks:
        ax.set_xticks(sorted(ticks))
        ax.set_xticklabels([f"{t // 1000}k" if t >= 1000 else str(t) for t in sorted(ticks)])
        ax.minorticks_off()
    ax.set_xlabel("stored samples p")
    ax.set_ylabel("failure rate (%)")
    first = runs[0]
    n = first["results"][0]["targets"] if first["results"] else "?"
    ax.set_title(f"Reaching failures, {first['character']}, {first['protocol']} protocol, {n} targets")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    save_png(fig, path)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------
# Per-capture figures (the paper's Figure 4a and its companions), drawn from track.npz
# ---------------------------------------------------------------------------------------------

PLOT_FILES = ("path3d.png", "projections.png", "speed.png", "error.png", "torques.png", "thumbnail.png")
"""What :func:`plot_capture` writes into ``<capture>/plots/``."""

_METHOD_STYLE = {"dsmc": ("tab:blue", "DSMC"), "jacobian": ("tab:green", "Jacobian baseline")}
_AXES = "xyz"


def _interp(t, times, points):
    import numpy as np

    return np.stack([np.interp(t, times, points[:, k]) for k in range(3)], axis=1)


def _projection_planes(points) -> list[tuple[int, int]]:
    """The two coordinate planes in which the captured paths spread the most (largest product of the
    two axes' standard deviations): the most informative 2-D views."""
    import numpy as np

    sd = np.nanstd(points, axis=0)
    planes = [(0, 1), (0, 2), (1, 2)]
    return sorted(planes, key=lambda p: -sd[p[0]] * sd[p[1]])[:2]


def plot_capture(folder: Path, record: TrackRecord | None = None) -> list[Path]:
    """Write the per-capture figures into ``folder/plots/`` from ``folder/track.npz`` (or ``record``, its
    content already in memory).

    * ``path3d.png``: the captured end-point path of each arm with its targets, and the simulated
      paths (DSMC and baseline) overlaid, in 3-D (the paper's Figure 4a);
    * ``projections.png``: the same in the two most informative coordinate planes;
    * ``speed.png``: end-point speed against time, captured and simulated;
    * ``error.png``: distance between the simulated and captured end points against time;
    * ``torques.png``: each arm joint's torque against time, per method, with its limit;
    * ``thumbnail.png``: a small projection for the report's index.

    Returns the paths written. Every file is written atomically.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from pipeline.errors import InputError

    folder = Path(folder)
    record = record if record is not None else TrackRecord.load(folder)
    try:
        return _plot_capture(folder, record, plt, np)
    except (KeyError, IndexError, TypeError, ValueError, AttributeError) as exc:
        plt.close("all")
        raise InputError(folder, f"track.npz: cannot be drawn ({type(exc).__name__}: {exc})") from None


def _plot_capture(folder: Path, record: TrackRecord, plt: Any, np: Any) -> list[Path]:
    out_dir = folder / "plots"
    sides = record.sides
    methods = list(record.methods)
    captured, targets = record.captured, record.targets
    title = record.capture or folder.name
    written: list[Path] = []

    def save(fig, name: str) -> None:
        path = out_dir / name
        save_png(fig, path)
        plt.close(fig)
        written.append(path)

    def draw_paths(ax, dims, thin=False) -> None:
        for s in sides:
            for j, (_t, p) in enumerate(captured[s]):
                ax.plot(*(p[:, d] for d in dims), color="k", lw=0.8 if thin else 1.2,
                        label="captured" if (s, j) == (sides[0], 0) else None)
            if not thin:
                for j, (_t, p) in enumerate(targets[s]):
                    ax.plot(*(p[:, d] for d in dims), ".", color="tab:red", ms=3,
                            label="targets" if (s, j) == (sides[0], 0) else None)
            for m in methods:
                col, lab = _METHOD_STYLE.get(m, ("tab:gray", m))
                tm, pm = record.methods[m].times, record.methods[m].end_points[s]
                for j, (t, _) in enumerate(captured[s]):
                    sel = (tm >= t[0]) & (tm <= t[-1])
                    ax.plot(*(pm[sel][:, d] for d in dims), color=col, lw=0.8, alpha=0.85,
                            label=lab if (s, j) == (sides[0], 0) else None)

    # 3-D (Figure 4a)
    fig = plt.figure(figsize=(8, 7), dpi=110)
    ax = fig.add_subplot(projection="3d")
    draw_paths(ax, (0, 1, 2))
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    ax.set_zlabel("z (m, up)")
    allp = np.concatenate([p for s in sides for _, p in captured[s]])
    ctr, half = (allp.max(0) + allp.min(0)) / 2, max(float((allp.max(0) - allp.min(0)).max()) / 2, 0.05)
    ax.set_xlim(ctr[0] - half, ctr[0] + half)
    ax.set_ylim(ctr[1] - half, ctr[1] + half)
    ax.set_zlim(ctr[2] - half, ctr[2] + half)
    ax.set_title(f"{title}: end-point paths ({', '.join(sides)} arm{'s' if len(sides) > 1 else ''})")
    ax.legend(loc="upper left", fontsize=8)
    save(fig, "path3d.png")

    planes = _projection_planes(allp)
    fig, axs = plt.subplots(1, 2, figsize=(12, 5.5), dpi=110)
    for ax, (a, b) in zip(axs, planes, strict=True):
        draw_paths(ax, (a, b))
        ax.set_xlabel(f"{_AXES[a]} (m)")
        ax.set_ylabel(f"{_AXES[b]} (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.set_title(f"{_AXES[a]}-{_AXES[b]} plane")
    axs[0].legend(fontsize=8)
    fig.suptitle(f"{title}: end-point paths, two most informative projections")
    fig.tight_layout()
    save(fig, "projections.png")

    # Speed and error against time, one row per arm.
    fig_s, axs_s = plt.subplots(len(sides), 1, figsize=(12, 3.2 * len(sides)), dpi=110, squeeze=False)
    fig_e, axs_e = plt.subplots(len(sides), 1, figsize=(12, 3.2 * len(sides)), dpi=110, squeeze=False)
    for row, s in enumerate(sides):
        ax_s, ax_e = axs_s[row, 0], axs_e[row, 0]
        for j, (t, p) in enumerate(captured[s]):
            if len(t) < 3:
                continue
            ax_s.plot(t, _speed(t, p), color="k", lw=1, label="captured" if j == 0 else None)
            for m in methods:
                col, lab = _METHOD_STYLE.get(m, ("tab:gray", m))
                x = _interp(t, record.methods[m].times, record.methods[m].end_points[s])
                ax_s.plot(t, _speed(t, x), color=col, lw=0.8, label=lab if j == 0 else None)
                ax_e.plot(t, 100 * np.linalg.norm(x - p, axis=1), color=col, lw=0.8, label=lab if j == 0 else None)
        for ax, what in ((ax_s, "speed (m/s)"), (ax_e, "error (cm)")):
            ax.set_ylabel(f"{s}: {what}")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8, loc="upper right")
        ax_s.set_xlabel("time (s)")
        ax_e.set_xlabel("time (s)")
    fig_s.suptitle(f"{title}: end-point speed")
    fig_e.suptitle(f"{title}: distance from the captured end point")
    fig_s.tight_layout()
    fig_e.tight_layout()
    save(fig_s, "speed.png")
    save(fig_e, "error.png")

    # Joint torques, one panel per arm and method.
    n_m = max(1, len(methods))
    fig, axs = plt.subplots(len(sides), n_m, figsize=(6.5 * n_m, 3.4 * len(sides)), dpi=110, squeeze=False,
                            sharey="row")
    for row, s in enumerate(sides):
        dofs = list(record.arm_dofs[s])
        limits = record.torque_limits.get(s)
        for col_i, m in enumerate(methods):
            ax = axs[row, col_i]
            r = record.methods[m]
            tau = r.tau[:, dofs]
            for k, d in enumerate(dofs):
                ax.plot(r.times, tau[:, k], lw=0.7, label=r.dof_names[d].replace(f"{s}_", ""))
            if limits:
                ax.axhline(max(limits), color="k", lw=0.6, ls=":")
                ax.axhline(-max(limits), color="k", lw=0.6, ls=":")
            ax.set_title(f"{_METHOD_STYLE.get(m, ('', m))[1]}, {s} arm", fontsize=10)
            ax.set_xlabel("time (s)")
            ax.grid(alpha=0.3)
        axs[row, 0].set_ylabel("torque (N·m)")
        axs[row, -1].legend(fontsize=7, loc="upper right", ncol=2)
    fig.suptitle(f"{title}: arm joint torques")
    fig.tight_layout()
    save(fig, "torques.png")

    fig, ax = plt.subplots(figsize=(3.2, 2.4), dpi=80)
    draw_paths(ax, planes[0], thin=True)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_axis_off()
    fig.tight_layout(pad=0.1)
    save(fig, "thumbnail.png")
    return written


def _speed(t, p):
    """Speed (m/s) of a path ``p`` ``(N, 3)`` at ``t`` ``(N,)``, central differences."""
    import numpy as np

    return np.linalg.norm(np.gradient(p, t, axis=0), axis=1)
