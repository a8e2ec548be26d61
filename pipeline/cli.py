"""The ``dsmc`` command line: argument parsing, config resolution, stage wiring and exit codes.

Exit codes: 0 success; 2 bad input or usage (one line ``error: <file>: <reason>``); 3 a batch in
which some inputs failed and others succeeded; 1 an internal bug. ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import argparse
import json
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path

from pipeline import __version__
from pipeline.config import Config, describe, load_config
from pipeline.errors import PipelineError, UsageError

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT, EXIT_PARTIAL = 0, 1, 2, 3


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors in our one-line format instead of exiting by itself."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(self.prog, message)


def _common() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("config")
    g.add_argument("--config", metavar="FILE", help="YAML config naming what it changes (every key: configs/default.yaml)")
    g.add_argument(
        "--set", metavar="SECTION.KEY=VALUE", action="append", default=[], dest="overrides",
        help="override one config value (repeatable), e.g. --set ingest.units=cm or --set track.tracking.v_max=5",
    )
    g.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def build_parser() -> argparse.ArgumentParser:
    common = _common()
    parser = _Parser(
        prog="dsmc",
        description="Motion-capture retargeting with a learned sensory-motor controller (DSMC).",
    )
    parser.add_argument("--version", action="version", version=f"dsmc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("inspect", parents=[common], help="describe one capture file")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("ingest", parents=[common], help="capture files -> canonical captures (.npz)")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="files, folders (recursive) or globs")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--as", dest="save_as", choices=("npz", "mcap"), default="npz",
        help="on-disk form: npz (default) or mcap (lossless, also opens in Foxglove)",
    )

    p = sub.add_parser("config", parents=[common], help="print the resolved config, or every key with its doc")
    p.add_argument("--doc", action="store_true", help="every section and key with its default and meaning")

    sub.add_parser("landmarks", parents=[common], help="list the landmark presets")

    sub.add_parser("characters", parents=[common], help="list the built-in characters")

    p = sub.add_parser("learn", parents=[common], help="learn the character's sensory-motor map (cached)")
    p.add_argument("--character", metavar="NAME", help="a built-in character (default, paper6dof) or a character YAML (default: character.name)")
    p.add_argument("--samples", type=int, metavar="N", help="samples p to store (default: learn.samples)")
    p.add_argument("--learner", choices=("naive", "active"), help="default: learn.learner")
    p.add_argument("--seed", type=int, metavar="S", help="exploration seed (default: learn.seed)")
    p.add_argument("--models", metavar="DIR", help="model cache folder (default: data/models in a checkout)")
    p.add_argument("--force", action="store_true", help="relearn even if the cache holds this map")

    p = sub.add_parser("subsample", parents=[common], help="retarget and sub-sample captures into via-point targets")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="capture files, folders or globs")
    p.add_argument("--out", required=True, metavar="DIR", help="writes DIR/<capture>/targets.json")

    p = sub.add_parser("run", parents=[common], help="the whole pipeline: ingest to metrics, per capture")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="capture files, folders or globs")
    p.add_argument("--out", required=True, metavar="DIR", help="results folder (DIR/<capture>/, summary.csv, run.json)")
    p.add_argument("--models", metavar="DIR", help="model cache folder (default: data/models in a checkout)")
    p.add_argument("--jobs", "-j", type=int, metavar="N", help="captures in parallel (default: all cores)")
    p.add_argument("--executor", choices=("local", "dask"), default="local",
                   help="local processes, or a Dask cluster (a LocalCluster on 127.0.0.1 unless --scheduler)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="with --executor dask: an existing scheduler, e.g. tcp://host:8786")
    p.add_argument("--force", action="store_true", help="redo every capture, even those whose outputs are up to date")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar and no per-capture table")
    p.add_argument("--log-json", metavar="FILE", help="append one JSON line per capture event to FILE")

    p = sub.add_parser("report", parents=[common], help="rebuild plots, videos and the HTML report of a dsmc run folder")
    p.add_argument("dir", metavar="DIR", help="a dsmc run --out folder")
    p.add_argument("--no-video", action="store_true", help="keep the videos as they are (faster)")

    p = sub.add_parser("export", parents=[common], help="export the simulated motion of a dsmc run folder again (BVH, CSV, .mot)")
    p.add_argument("dir", metavar="RUN_DIR", help="a dsmc run --out folder")
    p.add_argument("--format", metavar="F[,F...]", help="bvh, csv, mot (default: export.formats)")
    p.add_argument("--method", metavar="M[,M...]", help="dsmc, jacobian (default: every method the run tracked)")

    p = sub.add_parser("compare", parents=[common], help="per-capture metric differences between two runs")
    p.add_argument("dir_a", metavar="DIR_A")
    p.add_argument("dir_b", metavar="DIR_B")
    p.add_argument("--html", metavar="FILE", help="where the HTML comparison goes (default: DIR_B/compare.html)")
    p.add_argument("--json", metavar="FILE", help="also write the differences as JSON")

    p = sub.add_parser("bench", parents=[common], help="benchmarks (JSON results)")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH", parser_class=_Parser)
    b = bsub.add_parser("ingest", parents=[common], help="reader throughput and memory per file")
    b.add_argument("inputs", nargs="*", metavar="INPUT", help="files or folders (default: data/samples)")
    b.add_argument("--repeat", type=int, default=3, help="timed repetitions per file (median is kept)")
    b.add_argument("--json", metavar="FILE", help="write the results here")
    b = bsub.add_parser("reach", parents=[common], help="the paper's reaching benchmark (full dynamics)")
    b.add_argument("--controller", choices=("jacobian", "dsmc"), default="dsmc", help="direction provider (default: dsmc)")
    b.add_argument("--learner", choices=("naive", "active"), help="dsmc: how the map is learned (default: config)")
    b.add_argument(
        "--samples", metavar="N[,N...]",
        help="dsmc: map sizes to benchmark, one results entry each (default: learn.samples)",
    )
    b.add_argument("--models", metavar="DIR", help="dsmc: where learned maps are cached")
    b.add_argument("--plot", metavar="FILE.png", help="draw failure rate against map size")
    b.add_argument("--character", metavar="NAME", help="a built-in character (default, paper6dof) or a character YAML (default: character.name)")
    b.add_argument("--targets", type=int, default=1000)
    b.add_argument("--protocol", choices=("central", "full"), default="central")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--side", choices=("left", "right"), default="right")
    b.add_argument("--json", metavar="FILE", help="write the results here")
    b = bsub.add_parser("plot", parents=[common], help="draw one figure from several reach results")
    b.add_argument("results", nargs="+", metavar="RESULT.json")
    b.add_argument("--out", required=True, metavar="FILE.png")
    b = bsub.add_parser("step", parents=[common], help="physics steps/s: bare, under PID + baseline, under PID + DSMC")
    b.add_argument("--character", metavar="NAME")
    b.add_argument("--steps", type=int, default=20000)
    b.add_argument("--models", metavar="DIR", help="where the DSMC's learned map is cached")
    b.add_argument("--json", metavar="FILE", help="write the results here")
    b = bsub.add_parser("track", parents=[common], help="wall time of tracking whole captures, per method")
    b.add_argument("inputs", nargs="+", metavar="INPUT")
    b.add_argument("--models", metavar="DIR", help="where learned maps are cached")
    b.add_argument("--json", metavar="FILE", help="write the results here")
    b = bsub.add_parser("video", parents=[common], help="drawing and encoding the video: CPU ms per frame")
    b.add_argument("inputs", nargs="*", metavar="INPUT", help="files or folders (default: the bundled wave)")
    b.add_argument("--models", metavar="DIR", help="where learned maps are cached")
    b.add_argument("--json", metavar="FILE", help="write the results here")
    b = bsub.add_parser("export", parents=[common], help="what the motion export adds to each capture's processing")
    b.add_argument("inputs", nargs="*", metavar="INPUT", help="files or folders (default: data/samples)")
    b.add_argument("--models", metavar="DIR", help="where learned maps are cached")
    b.add_argument("--json", metavar="FILE", help="write the results here")
    b = bsub.add_parser("batch", parents=[common], help="dsmc run throughput with 1 and 2 workers, scaling efficiency")
    b.add_argument("inputs", nargs="*", metavar="INPUT", help="files or folders (default: data/samples)")
    b.add_argument("--workers", default="1,2", metavar="N[,N...]")
    b.add_argument("--executor", choices=("local", "dask"), default="local")
    b.add_argument("--models", metavar="DIR", help="where learned maps are cached")
    b.add_argument("--json", metavar="FILE", help="write the results here")
    b = bsub.add_parser("ablation", parents=[common], help="the DSMC in each loop x body dynamics, on the samples and the reach benchmark")
    b.add_argument("inputs", nargs="*", metavar="INPUT", help="files or folders (default: data/samples)")
    b.add_argument("--targets", type=int, default=1000, help="reach problems per protocol")
    b.add_argument("--protocols", default="central,full", metavar="P[,P...]")
    b.add_argument("--loops", default="planned,sensory", metavar="L[,L...]")
    b.add_argument("--dynamics", default="model,learned,pid", metavar="D[,D...]")
    b.add_argument("--parts", default="samples,reach", metavar="samples,reach")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--models", metavar="DIR", help="where the learned map and dynamics are cached")
    b.add_argument("--json", metavar="FILE", help="write the results here")
    b = bsub.add_parser("dynamics", parents=[common], help="learned dynamics: learning time, memory, query latency, error")
    b.add_argument("--character", metavar="NAME")
    b.add_argument("--json", metavar="FILE", help="write the results here")
    b = bsub.add_parser("map", parents=[common], help="learned map: query latency, learning throughput, memory")
    b.add_argument("--character", metavar="NAME")
    b.add_argument(
        "--samples", type=int, default=60000, help="size of the (cached) naive map that is queried, and of the synthetic map"
    )
    b.add_argument("--queries", type=int, default=2000, help="timed queries (each: both arms)")
    b.add_argument("--learn-samples", type=int, default=10000, help="samples learned afresh per learner, timed")
    b.add_argument("--models", metavar="DIR", help="where learned maps are cached")
    b.add_argument("--json", metavar="FILE", help="write the results here")
    return parser


def resolve_config(path: str | Path | None, overrides: Sequence[str] = ()) -> Config:
    """The config every command runs with: :func:`pipeline.config.load_config` plus the registries' checks
    (landmark presets), so that a bad value is one line before any work starts."""
    from pipeline import landmarks

    return load_config(path, overrides, checks=(landmarks.check_config,))


def _config(args: argparse.Namespace) -> Config:
    return resolve_config(args.config, args.overrides)


def _progress(enabled: bool, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm

    def wrap(items):
        return tqdm(items, desc=desc, unit="file", file=sys.stderr, disable=None, dynamic_ncols=True)

    return wrap


def cmd_inspect(args: argparse.Namespace) -> int:
    from pipeline import ingest

    cfg = _config(args)
    d = ingest.inspect_file(Path(args.file), cfg)
    if args.json:
        print(json.dumps(d))
    else:
        print(ingest.format_description(d))
    return EXIT_OK


def cmd_ingest(args: argparse.Namespace) -> int:
    from pipeline import ingest

    cfg = _config(args)
    files = ingest.expand_inputs(args.inputs)
    out = Path(args.out)
    results = ingest.ingest_batch(
        files, out, cfg, _progress(not args.no_progress, "ingest"), save_as=args.save_as
    )
    for r in results:
        if r.capture is not None:
            for w in r.capture.warnings:
                print(f"warning: {r.file}: {w}", file=sys.stderr)
        elif r.error:
            print(f"error: {r.error}", file=sys.stderr)
    print(ingest.format_table(results))
    ok = sum(r.status == "ok" for r in results)
    print(f"{ok} of {len(results)} captures written to {out} (summary: {out / 'summary.csv'})")
    if any(r.status == "internal-error" for r in results):
        return EXIT_INTERNAL
    if ok == len(results):
        return EXIT_OK
    return EXIT_PARTIAL if ok else EXIT_INPUT


def cmd_config(args: argparse.Namespace) -> int:
    if args.doc:
        print(describe(), end="")
        return EXIT_OK
    cfg = _config(args)
    print(json.dumps({"config": cfg.to_json(), "sha256": cfg.digest()}, indent=2))
    return EXIT_OK


def cmd_landmarks(args: argparse.Namespace) -> int:
    from pipeline import landmarks

    for p in landmarks.PRESETS:
        print(f"{p.name:<18} {p.description}")
    print("\nlandmarks: " + ", ".join(landmarks.LANDMARKS))
    print("map your own names with --set 'landmarks.mapping={right_wrist: RWRI, ...}' or in a config file")
    return EXIT_OK


def cmd_characters(args: argparse.Namespace) -> int:
    from pipeline.sim.spec import available_characters, load_spec, resolve_character_path

    for name in available_characters():
        print(f"{name:<12} {load_spec(resolve_character_path(name)).description}")
    print("\nyour own: --set character.name=path/to/character.yaml (a model file: URDF, SDF, MJCF or .skel, and its arms)")
    return EXIT_OK


def cmd_learn(args: argparse.Namespace) -> int:
    import dataclasses

    from pipeline import learn
    from pipeline.sim.character import Character

    cfg = _config(args)
    changes = {k: v for k, v in (("samples", args.samples), ("learner", args.learner), ("seed", args.seed)) if v is not None}
    lcfg = dataclasses.replace(cfg.learn, **changes)
    character = Character.load(args.character or cfg.character.name, height_m=cfg.character.height_m)
    bars = []

    def progress(stored: int, target: int) -> None:
        if not bars:  # opened on the first report only: a cached map shows no bar
            from tqdm import tqdm

            bars.append(tqdm(total=target, desc="learn", unit="sample", file=sys.stderr, disable=None, dynamic_ncols=True))
        bars[0].update(stored - bars[0].n)

    try:
        _, info = learn.load_or_learn(
            character, lcfg, args.models, force=args.force, progress=None if args.no_progress else progress
        )
    finally:
        for bar in bars:
            bar.close()
    st = info["stats"]
    for w in list(info.get("warnings", [])) + list(st["warnings"]):
        print(f"warning: {character.name}: {w}", file=sys.stderr)
    what = (
        f"reused the cached map (learned in {info['original_learn_seconds']:.1f} s)"
        if info["cached"]
        else f"learned the map in {info['learn_seconds']:.1f} s ({st['samples_per_s']:.0f} samples/s, "
        f"{st['candidates_per_s']:.0f} candidates/s)"
    )
    print(f"{character.name}, {st['side']} arm, {st['learner']} learner: {what}")
    print(
        f"{st['samples']} samples from {st['candidates']} candidates (acceptance {100 * st['acceptance']:.1f}%), "
        f"{st['bytes_per_sample']:.0f} bytes/sample"
    )
    q = st["quality"]
    print(
        f"map quality on {q['pairs']} held-out pairs: produced hand direction off by median {q['median_deg']:.1f} deg, "
        f"p90 {q['p90_deg']:.1f} deg, {100 * q['frac_over_90']:.2f}% beyond 90 deg"
    )
    print(f"map: {info['path']}")
    return EXIT_OK


def cmd_bench(args: argparse.Namespace) -> int:
    from pipeline import bench

    cfg = _config(args)
    samples_dir = str(Path(__file__).resolve().parent.parent / "data" / "samples")
    if args.bench == "ingest":
        inputs = args.inputs or [samples_dir]
        result = bench.bench_ingest(inputs, cfg, repeat=args.repeat, progress=_progress(not args.no_progress, "bench ingest"))
        print(bench.format_ingest_table(result))
    elif args.bench == "reach":
        if args.targets < 1:
            raise UsageError("--targets", "must be at least 1")
        samples = None
        if args.samples:
            try:
                samples = [int(x) for x in args.samples.split(",") if x.strip()]
            except ValueError:
                raise UsageError("--samples", f"{args.samples!r}: expected N[,N...]") from None
            if not samples or min(samples) < 1:
                raise UsageError("--samples", "map sizes must be positive")
        controller = args.controller
        if controller != "dsmc" and (samples or args.learner):
            raise UsageError("--samples", "--samples and --learner apply to --controller dsmc")
        result = bench.bench_reach(
            cfg, controller=controller, character=args.character, targets=args.targets,
            protocol=args.protocol, seed=args.seed, side=args.side, learner=args.learner,
            samples=samples, models=args.models,
            progress=_progress(not args.no_progress, "bench reach"),
        )
        for r in result["results"]:
            lo, hi = r["ci95"]
            print(
                f"{result['controller']} on {result['character']} ({result['protocol']}): "
                f"{r['failures']}/{r['targets']} failed = {100 * r['failure_rate']:.2f}% "
                f"[95% CI {100 * lo:.2f}-{100 * hi:.2f}%], median reach {r['median_time_s']} s"
                + (f" (p = {r['samples']})" if "samples" in r else "")
            )
        if args.plot:
            from pipeline.viz.plots import plot_reach

            plot_reach(result, Path(args.plot))
            print(f"plot: {args.plot}")
    elif args.bench == "plot":
        from pipeline.viz.plots import plot_reach

        runs = []
        for f in args.results:
            try:
                runs.append(json.loads(Path(f).read_text()))
            except (OSError, ValueError) as exc:
                raise UsageError(f, f"not a readable reach result ({exc})") from None
            if runs[-1].get("benchmark") != "reach":
                raise UsageError(f, "not a dsmc bench reach result")
        plot_reach(runs, Path(args.out))
        print(f"plot: {args.out}")
        return EXIT_OK
    elif args.bench == "step":
        if args.steps < 1:
            raise UsageError("--steps", "must be at least 1")
        result = bench.bench_step(cfg, character=args.character, steps=args.steps, models=args.models)
        print(
            f"{result['character']} ({result['dofs']} DoF): bare {result['bare_steps_per_s']:.0f} steps/s; "
            f"PID holding {result['pid_steps_per_s']:.0f} (+{100 * result['pid_overhead']:.0f}%)"
        )
        for k in ("jacobian", "dsmc"):
            print(
                f"  PID + {k} tracking: {result[f'{k}_steps_per_s']:.0f} steps/s "
                f"(+{100 * result[f'{k}_overhead']:.0f}%; its {result['kin_hz']:.0f} Hz kinematic loop "
                f"+{100 * result[f'{k}_kinematic_share']:.0f}% of bare stepping, timed in its ticks; "
                f"the whole run +{100 * result[f'{k}_run_share']:.0f}% over PID holding)"
            )
    elif args.bench == "batch":
        try:
            workers = [int(x) for x in args.workers.split(",") if x.strip()]
        except ValueError:
            raise UsageError("--workers", f"{args.workers!r}: expected N[,N...]") from None
        if not workers or min(workers) < 1:
            raise UsageError("--workers", "worker counts must be positive")
        result = bench.bench_batch(cfg, args.inputs or [samples_dir], workers=workers,
                                   executor=args.executor, models=args.models)
        for r in result["runs"]:
            eff = r["scaling_efficiency"]
            print(f"{r['workers']} worker(s): {r['capture_seconds']:.1f} capture-s in {r['wall_s']:.1f} s = "
                  f"{r['capture_seconds_per_wall_second']:.2f} capture-s per s"
                  + (f", scaling efficiency {100 * eff:.0f}%" if eff is not None and r["workers"] > 1 else ""))
    elif args.bench == "export":
        result = bench.bench_export(cfg, args.inputs or [samples_dir], models=args.models)
        for r in result["results"]:
            share = r["export_share"]
            print(f"{r['file']} ({r['duration_s']:.1f} s): export {r['export_s']:.2f} s against "
                  f"{r['other_stages_s']:.1f} s for the other stages" + (f" (+{100 * share:.1f}%)" if share else ""))
    elif args.bench == "video":
        result = bench.bench_video(cfg, args.inputs or [str(Path(samples_dir) / "cmu_13_26_direct_traffic_wave.bvh")],
                                   models=args.models)
        for r in result["results"]:
            if "frames" not in r:
                print(f"{r['file']}: {r['status']}")
                continue
            sizes = ", ".join(f"{f} {mb:.1f} MB" for f, mb in r["mb"].items())
            alone = ", ".join(f"{f} {ms:.1f}" for f, ms in r["format_ms"].items())
            print(f"{r['file']} ({r['frames']} frames {r['width']}x{r['height']}): {r['total_ms']:.1f} ms CPU a frame "
                  f"(drawing {r['draw_ms']:.1f}, encoding {r['encode_ms']:.1f}; each file alone {alone}); {sizes}")
    elif args.bench == "track":
        result = bench.bench_track(cfg, args.inputs, models=args.models)
        for r in result["results"]:
            line = f"{r['file']} ({r['duration_s']:.1f} s): prepare {r['prepare_s']:.2f} s"
            for m in cfg.run.methods:
                line += (f"; {m} {r[m]['wall_s']:.1f} s wall ({r[m]['real_time_factor']:.1f}x real time, "
                         f"{r[m]['bare_ratio']:.2f}x bare stepping")
                line += f", planning {r[m]['plan_s']:.1f} s)" if r[m]["loop"] == "planned" else ")"
            print(line + f"; bare stepping {r['bare_real_time_factor']:.1f}x real time")
    elif args.bench == "map":
        if min(args.samples, args.queries, args.learn_samples) < 1:
            raise UsageError("--samples", "--samples, --queries and --learn-samples must be at least 1")
        result = bench.bench_map(
            cfg, character=args.character, samples=args.samples, queries=args.queries,
            learn_samples=args.learn_samples, models=args.models,
        )
        qr, mem = result["query"], result["memory"]
        print(
            f"map query ({qr['samples']} samples, K={qr['n_neighbors']}, both arms): median "
            f"{qr['median_us']:.0f} us, p99 {qr['p99_us']:.0f} us (eps {qr['search_eps']:g}: median "
            f"{qr['eps_median_us']:.0f} us, p99 {qr['eps_p99_us']:.0f} us); memory {mem['bytes_per_sample']:.0f} B/sample"
        )
        for r in result["direction"]:
            print(
                f"controller query, one arm, eps {r['eps']:g}: median {r['median_us']:.0f} us, p99 {r['p99_us']:.0f} us; "
                f"alignment with the direction asked: mean {r['alignment_mean']:.4f}, 5th percentile {r['alignment_p05']:.3f}"
            )
        for learner, r in result["learn"].items():
            print(f"learning ({learner}): {r['samples_per_s']:.0f} samples/s, {r['candidates_per_s']:.0f} candidates/s")
        for r in result["synthetic"]["query"]:
            print(
                f"GRNN alone, synthetic map ({r['n_samples']} samples, {r['n_state']} joints): predict_full median "
                f"{r['median_us']:.0f} us, p99 {r['p99_us']:.0f} us, search {r['kneighbors_median_us']:.0f} us; "
                f"{r['bytes_per_sample']:.0f} B/sample"
            )
        for r in result["synthetic"]["insert"]:
            print(f"GRNN alone, growing a synthetic map in chunks of {r['chunk']}: {r['points_per_s']:.0f} samples/s")
    elif args.bench == "ablation":
        from pipeline import ablation

        choices = {"--loops": (args.loops, ablation.LOOPS), "--dynamics": (args.dynamics, ablation.DYNAMICS),
                   "--protocols": (args.protocols, ("central", "full")), "--parts": (args.parts, ("samples", "reach"))}
        picked = {}
        for flag, (value, allowed) in choices.items():
            picked[flag] = [x.strip() for x in value.split(",") if x.strip()]
            if not picked[flag] or any(x not in allowed for x in picked[flag]):
                raise UsageError(flag, f"{value!r}: expected names from {', '.join(allowed)}")
        if args.targets < 1:
            raise UsageError("--targets", "must be at least 1")
        result = ablation.bench_ablation(
            cfg, args.inputs or [samples_dir], loops=picked["--loops"], dynamics=picked["--dynamics"],
            protocols=picked["--protocols"], parts=picked["--parts"], targets=args.targets, seed=args.seed,
            models=args.models, progress=_progress(not args.no_progress, "bench ablation"), log=print)
    elif args.bench == "dynamics":
        from pipeline import ablation

        result = ablation.bench_dynamics(cfg, character=args.character)
        q = result["query_us"]
        print(f"{result['character']}: learned in {result['learn_cpu_seconds']:.1f} s CPU ({result['postures']} postures, "
              f"{result['probes']} probes), {result['memory_bytes'] / 1e6:.1f} MB; query: static torque {q['static_torque']:.0f} us, "
              f"inertias {q['inertia_diagonal']:.0f} us, {q['path_row']:.0f} us per path row")
        for s, e in result["errors"].items():
            print(f"  {s}: static torque RMS error {', '.join(f'{x:.3f}' for x in e['static_rms_error_nm'])} N·m "
                  f"(gravity RMS {', '.join(f'{x:.2f}' for x in e['gravity_rms_nm'])}); inertia median error "
                  f"{', '.join(f'{100 * x:.1f}%' for x in e['inertia_rel_error_median'])}")
    else:
        raise UsageError("dsmc bench", "choose a benchmark: ingest, reach, plot, step, map, track, export, batch, ablation, dynamics")
    if args.json:
        from pipeline.canonical import write_bytes_atomic

        write_bytes_atomic(Path(args.json), (json.dumps(result, indent=2) + "\n").encode())
        print(f"results: {args.json}")
    return EXIT_OK


def cmd_subsample(args: argparse.Namespace) -> int:
    from pipeline.run import subsample_batch

    cfg = _config(args)
    rows = subsample_batch(args.inputs, Path(args.out), cfg, progress=_progress(not args.no_progress, "subsample"))
    failed = 0
    for r in rows:
        if r["status"] != "ok":
            failed += 1
            print(f"error: {r['error']}", file=sys.stderr)
            continue
        for side, segs in r["arms"].items():
            n = sum(s["targets"] for s in segs)
            samples = sum(s["samples"] for s in segs)
            worst = max(s["max_error_m"] for s in segs)
            print(
                f"{r['capture']} {side}: {n} targets from {samples} samples in {len(segs)} segment(s) "
                f"(compression {100 * (1 - n / samples):.1f}%, max error {1000 * worst:.1f} mm)"
            )
    print(f"targets: {args.out}/<capture>/targets.json")
    return _batch_exit(rows)


def _batch_exit(rows) -> int:
    if any(r.get("internal") for r in rows):
        return EXIT_INTERNAL
    ok = sum(r["status"] == "ok" for r in rows)
    if ok == len(rows):
        return EXIT_OK
    return EXIT_PARTIAL if ok else EXIT_INPUT


def cmd_run(args: argparse.Namespace) -> int:
    from pipeline.batch import run_batch

    cfg = _config(args)
    out = Path(args.out)
    res = run_batch(
        args.inputs, out, cfg, jobs=args.jobs, executor=args.executor, scheduler=args.scheduler,
        force=args.force, models=args.models, debug=args.debug,
        progress=not (args.no_progress or args.quiet), log_json=args.log_json,
    )
    rows = res.rows
    for r in rows:
        if r["status"] != "ok":
            print(f"error: {r['error']}", file=sys.stderr)
    if not args.quiet:
        width = max(len(r["capture"]) for r in rows)
        for r in rows:
            line = f"{r['capture']:<{width}}  {'skipped' if r.get('skipped') else r['status']:<7}"
            for m, arms in r.get("results", {}).items():
                for side, v in arms.items():
                    if side == "body":  # the whole body's metrics beside the arms
                        mpjpe = v.get("mpjpe_mm")
                        line += f"  {m}/body: mpjpe {mpjpe:.1f} mm" if mpjpe is not None else ""
                        continue
                    rel = v.get("rmse_lag_rel")
                    line += (
                        f"  {m}/{side}: rmse_lag {100 * rel:.1f}% L, {v['targets_reached']}/{v['targets']} targets"
                        if rel is not None and rel == rel else f"  {m}/{side}: -"
                    )
            print(line)
        total = sum(res.stage_seconds.values())
        if total > 0:
            parts = ", ".join(f"{k} {v:.1f} s ({100 * v / total:.0f}%)" for k, v in
                              sorted(res.stage_seconds.items(), key=lambda kv: -kv[1]))
            print(f"time by stage (all captures): {parts}")
    ok = sum(r["status"] == "ok" for r in rows)
    skipped = f", {res.skipped} up to date and skipped" if res.skipped else ""
    print(f"{ok} of {len(rows)} captures ok{skipped} in {res.seconds:.1f} s; results in {out} "
          f"(summary: {out / 'summary.csv'}, manifest: {out / 'run.json'})")
    print(f"report: {out / 'report.html'}")
    return _batch_exit(rows)


def cmd_report(args: argparse.Namespace) -> int:
    from pipeline.report import rebuild_report

    cfg = _config(args)
    path = rebuild_report(args.dir, cfg, videos=not args.no_video, progress=_progress(not args.no_progress, "report"))
    print(f"report: {path}")
    return EXIT_OK


def _names(flag: str, text: str | None, valid: Sequence[str]) -> tuple[str, ...] | None:
    if text is None:
        return None
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [n for n in names if n not in valid]
    if not names or bad or len(set(names)) != len(names):
        raise UsageError(flag, f"{text!r}: expected distinct names from {', '.join(valid)}")
    return names


def cmd_export(args: argparse.Namespace) -> int:
    import dataclasses

    from pipeline.config import EXPORT_FORMATS, RUN_METHODS
    from pipeline.run import export_run

    cfg = _config(args)
    formats = _names("--format", args.format, EXPORT_FORMATS)
    if formats:
        cfg = dataclasses.replace(cfg, export=dataclasses.replace(cfg.export, formats=formats))
    rows = export_run(args.dir, cfg, methods=_names("--method", args.method, RUN_METHODS),
                      progress=_progress(not args.no_progress, "export"))
    for r in rows:
        if r["status"] != "ok":
            print(f"{'error' if r['status'] == 'failed' else 'skipped'}: {r['error']}", file=sys.stderr)
        else:
            n = sum(len(v) - 1 for v in r["files"].values())
            print(f"{r['capture']}: {n} file(s) in {Path(args.dir) / r['capture'] / 'export'}")
    ok = sum(r["status"] == "ok" for r in rows)
    print(f"{ok} of {len(rows)} captures exported")
    if ok == len(rows):
        return EXIT_OK
    return EXIT_PARTIAL if ok else EXIT_INPUT


def cmd_compare(args: argparse.Namespace) -> int:
    from pipeline.report import compare_runs, format_comparison

    html = Path(args.html) if args.html else None
    cmp = compare_runs(Path(args.dir_a), Path(args.dir_b), html)
    print(format_comparison(cmp))
    if args.json:
        from pipeline.canonical import write_bytes_atomic

        write_bytes_atomic(Path(args.json), (json.dumps(cmp, indent=2) + "\n").encode())
        print(f"differences: {args.json}")
    print(f"comparison: {html or Path(args.dir_b) / 'compare.html'}")
    return EXIT_OK


COMMANDS = {
    "inspect": cmd_inspect,
    "ingest": cmd_ingest,
    "config": cmd_config,
    "landmarks": cmd_landmarks,
    "characters": cmd_characters,
    "learn": cmd_learn,
    "subsample": cmd_subsample,
    "run": cmd_run,
    "report": cmd_report,
    "export": cmd_export,
    "compare": cmd_compare,
    "bench": cmd_bench,
}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not args.command:
            parser.print_help()
            return EXIT_INPUT
        return COMMANDS[args.command](args)
    except PipelineError as exc:
        if debug:
            traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return EXIT_OK
    except Exception as exc:  # an internal bug: say so, in one line unless --debug
        if debug:
            traceback.print_exc()
        else:
            print(
                f"error: internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)",
                file=sys.stderr,
            )
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
