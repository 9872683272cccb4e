"""The ``bioimp`` command line.

Each sub-command is a thin shell over the public API: it parses arguments, calls the library and
prints or writes what came back. Bad input ends with a one-line ``error: ...`` and exit status 2.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys

from bioimp import __version__, errors, rundir
from bioimp.errors import BioimpError

# rad, added to the start pose to make the demo goal (a reach using every joint)
DEMO_OFFSET = (0.4, 0.3, -0.3, 0.4, 0.5, -0.4, 0.6)
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _cmd_demo(args: argparse.Namespace) -> int:
    """Stage 1 end to end on the built-in Baxter arm: synthesise, fit, roll out, report."""
    import jax
    import numpy as np

    from bioimp import adaptation, demos, dmp, robots, sim

    model = robots.load(args.robot)
    dt = float(model.opt.timestep)
    start = np.asarray(model.key_qpos[0] if model.nkey else np.zeros(model.nq))
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    goal = np.clip(start + np.array(DEMO_OFFSET)[: model.nq], lo + 0.05, hi - 0.05)
    demo = demos.reach_with_detour(start, goal, args.duration, dt, amplitude=0.15)
    params = dmp.fit(demo, dt, n_basis=args.n_basis)
    x, _ = jax.jit(dmp.rollout, static_argnums=1)(params, len(demo), dt)
    err = np.asarray(x) - demo
    names = robots.joint_names(model)
    print(f"robot {args.robot}: {model.nq} joints, control rate {1 / dt:.0f} Hz")
    print(
        f"DMP fit to a {args.duration:.1f} s demonstration, {args.n_basis} basis functions per joint"
    )
    for j, name in enumerate(names):
        print(f"  {name:>4}: RMSE {np.sqrt(np.mean(err[:, j] ** 2)):.2e} rad")
    print(f"overall RMSE {np.sqrt(np.mean(err**2)):.2e} rad")

    gains = adaptation.paper("pouring")
    result = sim.simulate(model, params, gains, n_steps=len(demo), backend=args.backend)
    m = {k: np.asarray(v) for k, v in result.metrics.items()}
    print(
        f"closed loop, pouring gains (Sec. 4.1), backend {result.backend} on {result.device}: "
        f"tracking RMSE {m['rmse']:.3e} rad, max |e| {m['max_abs_error']:.3e} rad, "
        f"effort {m['effort']:.3g} (N m)^2, diverged {bool(m['diverged'])}"
    )
    print(
        "  final stiffness (N m/rad): "
        + " ".join(f"{k:.1f}" for k in m["stiffness_final"])
    )
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    """The quick table (one row per backend), or with ``--suite`` the full benchmark."""
    import json

    from bioimp import bench

    given = args.backends is not None
    names = args.backends if given else ",".join(bench.BENCH_BACKENDS)
    backends = [b.strip() for b in names.split(",") if b.strip()]
    bench.check_names("--backends", backends, bench.BENCH_BACKENDS)
    # the suite times the JAX backends named (default MJX alone)
    jax_backends = tuple(b for b in backends if b in bench.JAX_BENCH_BACKENDS)
    if args.suite and not given:
        jax_backends = bench.SUITE_BACKENDS
    elif args.suite and not jax_backends:
        raise BioimpError(
            "--backends: with --suite, name the JAX backends to time, from "
            + ", ".join(bench.JAX_BENCH_BACKENDS)
        )
    if args.batch < 1 or args.steps < 1:
        raise BioimpError("--batch and --steps: must be positive integers")
    if args.markdown and not args.suite:
        raise BioimpError("--markdown: writes the suite's table; give --suite with it")
    if not args.suite:
        result = bench.run(batch=args.batch, steps=args.steps, backends=backends)
        print(bench.table(result))
        if args.json:
            bench.write_json(result, args.json)
            print(f"wrote {args.json}")
        return 0
    try:
        batches = tuple(int(b) for b in args.batches.split(","))
    except ValueError as err:
        raise BioimpError(f"--batches: {err}") from None
    if not batches or min(batches) < 1 or args.grad_batch < 1:
        raise BioimpError("--batches and --grad-batch: must be positive integers")
    try:
        variants = json.loads(args.variants)
    except ValueError as err:
        raise BioimpError(f"--variants: not JSON ({err})") from None
    variants = bench.check_variants(variants, args.steps, "--variants")
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    parts = bench.check_names("--parts", parts, bench.SUITE_PARTS)
    if args.profile_steps <= 0:
        raise BioimpError(
            f"--profile-steps: must be a positive number of steps, got {args.profile_steps}"
        )

    def log(row):  # each row as it lands: a suite stopped midway keeps what it measured
        print(bench.row_line(row), flush=True)
        if args.json:
            bench.append_row(f"{args.json}.partial.jsonl", row)

    result = bench.suite(
        batches=batches,
        steps=args.steps,
        grad_batch=args.grad_batch,
        c_batch=args.batch,
        variants=variants,
        parts=parts,
        profile_dir=args.profile_dir,
        profile_steps=args.profile_steps,
        log=log,
        jax_backends=jax_backends,
    )
    if args.json:
        bench.write_json(result, args.json)
        print(f"wrote {args.json}")
    if args.markdown:
        bench.write_markdown(result, args.markdown)
        print(f"wrote {args.markdown}")
    return 0


def _cmd_tasks(args: argparse.Namespace) -> int:
    from bioimp import tasks

    for name in tasks.names():
        duration, description = tasks.describe(name)
        print(f"{name:<9} {duration:>5.1f} s  {description}")
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    """A task end to end: DMP fit, closed loop with the task's gains, figure and data files."""
    import numpy as np

    from bioimp import reproduce, tasks

    rundir.check_creatable(args.out)
    reproduce.check_out_dir(args.out, args.overwrite)
    video_options = _video_options(args) if args.video else None  # before the run
    mismatch = (
        None if args.mismatch is None else reproduce.parse_mismatch(args.mismatch)
    )
    task = tasks.get(args.task)
    reproduce.mismatch_plant(task.model(), mismatch)  # refused before anything is said
    print(
        f"task {task.name} ({task.source}): {task.duration:g} s at {task.control_rate:g} Hz, "
        f"{task.n_steps} steps"
    )
    if mismatch:
        print(
            "simulated arm differs from the compensated model: "
            + ", ".join(f"{k} = {v:g}" for k, v in mismatch.items())
        )
    rep = reproduce.run(task, backend=args.backend, mismatch=mismatch)
    extra = None
    if video_options is not None:
        from bioimp import video

        def extra(folder):
            video.write(video.from_reproduction(rep), folder, video_options)
            return video.VIDEO_FILE, video.STRIP_FILE

    paths = reproduce.write(rep, args.out, args.overwrite, extra=extra)
    m = {k: np.asarray(v) for k, v in rep.result.metrics.items()}
    if rep.dmp_fit_rmse is not None:
        print(f"DMP fit to the demonstration: RMSE {rep.dmp_fit_rmse:.2e} rad")
    print(
        f"closed loop on {rep.result.backend} ({rep.result.device}) in {rep.wall_s:.1f} s: "
        f"tracking RMSE {float(m['rmse']):.3e} rad, max |e| {float(m['max_abs_error']):.3e} rad, "
        f"effort {float(m['effort']):.3g} (N m)^2, diverged {bool(m['diverged'])}"
    )
    k = np.asarray(rep.result.traces["k"])
    print("stiffness K (N m/rad), start / max / final:")
    for j, joint in enumerate(rep.joint_names):
        print(f"  {joint:>4}: {k[0, j]:7.1f} {k[:, j].max():7.1f} {k[-1, j]:7.1f}")
    for path in paths:
        print(f"wrote {path}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    """Run (or resume) a sweep spec; print the best configurations and the paths written."""
    from bioimp import sweep

    spec = sweep.load_spec(args.spec)
    out = args.out or os.path.join("runs", spec.name)
    rundir.check_creatable(out)
    ray_address = False
    if args.ray or args.ray_address is not None:
        ray_address = args.ray_address  # None: a local Ray instance
    meta = sweep.run(
        spec,
        out,
        backend=args.backend,
        chunk_size=args.chunk_size,
        overwrite=args.overwrite,
        progress=not args.no_progress,
        ray_address=ray_address,
    )
    table = sweep.results.load(out)
    event = meta["events"][-1]
    env = event["environment"]
    if event["configs_computed"]:
        rate = event["steps_per_s"]
        print(
            f"{spec.name}: {meta['n_configs']} configurations x {meta['n_steps']} steps on "
            f"{meta['backend']} ({env['device']}): {event['configs_computed']} computed in "
            f"{event['chunks_computed']} chunks, {event['configs_verified']} verified from "
            f"before, {event['wall_s']:.1f} s"
            + (f", {rate:,.0f} steps/s" if rate else "")
        )
    else:
        print(
            f"{spec.name}: already complete, all {meta['n_configs']} configurations verified "
            f"({meta['wall_s']:.1f} s of compute recorded in {out}/sweep.json); nothing computed"
        )
    for path in event["chunks_recomputed_corrupt"]:
        print(f"recomputed the corrupt {path}")
    n_failed = int(sum(table["failed"].to_pylist()))
    n_div = int(sum(table["diverged"].to_pylist()))
    if n_failed == table.num_rows:
        print(
            f"all {n_failed} configurations failed ({n_div} diverged, the others saturated "
            f"their motors in more than {spec.score['max_saturation']:g} of the steps): no "
            "best configuration"
        )
    else:
        if n_failed:
            print(
                f"{n_failed} configurations failed (score inf): {n_div} diverged, "
                f"{n_failed - n_div} saturated their motors"
            )
        print(
            f"best by score = {spec.score['tracking']:g} * rmse + "
            f"{spec.score['effort']:g} * effort:"
        )
        print(sweep.results.format_best(table, [a.name for a in spec.axes], k=args.top))
    n_files = len(sweep.store.chunk_files(out))
    print(f"wrote {os.path.join(out, 'results')}/ ({n_files} Parquet files)")
    print(f"wrote {os.path.join(out, 'sweep.json')}")
    if not args.no_plots:
        for path in sweep.plots.plot_all(out):
            print(f"wrote {path}")
    return 0


def _video_options(args: argparse.Namespace):
    """`bioimp.video.VideoOptions` of --fps, --speed, --size, checked with the encoder and an
    OpenGL context before anything runs."""
    from bioimp import video

    width, height = video.parse_size(args.size)
    options = video.VideoOptions(
        fps=args.fps, speed=args.speed, width=width, height=height
    )
    video.check_available(options)
    return options


def _cmd_plot_video(args: argparse.Namespace) -> int:
    """A sweep's configuration (OUT/plots/video-ID.mp4) or a fit's before/after gains
    (OUT/before.mp4), simulated again on the C backend, as a video and a frame strip."""
    from bioimp import video

    options = _video_options(args)
    if os.path.isfile(os.path.join(args.out, "fit.json")):
        clip = video.fit_clip(args.out, args.video)
        names = (f"{args.video}.mp4", f"{args.video}-frames.png")
    else:
        clip, info = video.sweep_clip(args.out, args.video)
        cid, stored, now = info["config_id"], info["stored"], info["simulated"]
        print(
            f"configuration {cid}: rmse {now['rmse']:.4g} rad, effort {now['effort']:.4g} "
            f"(N m)^2 on the C backend (the sweep's {info['stored_backend']}: rmse "
            f"{stored['rmse']:.4g}, effort {stored['effort']:.4g}, score {stored['score']:.4g})"
        )
        names = (f"plots/video-{cid}.mp4", f"plots/frames-{cid}.png")
    for path in video.write(clip, args.out, options, *names):
        print(f"wrote {path}")
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    if args.video is not None:
        return _cmd_plot_video(args)
    from bioimp import sweep

    study = os.path.join(args.out, "sensitivity.json")
    if os.path.isfile(study) and not os.path.isdir(os.path.join(args.out, "results")):
        raise BioimpError(
            f"out: {args.out} is a sensitivity study, whose figures `bioimp sensitivity` "
            f"draws; `bioimp plot {os.path.join(args.out, 'samples')}` draws its samples "
            "as a sweep"
        )
    table = sweep.results.load(args.out)
    partial = sweep.results.completeness(table, sweep.results.metadata(args.out))
    if partial:
        print(f"{partial}: the sweep did not finish; run it again to compute the rest")
    for path in sweep.plots.plot_all(args.out):
        print(f"wrote {path}")
    return 0


def _cmd_sensitivity(args: argparse.Namespace) -> int:
    """A global sensitivity study: SALib samples evaluated as a sweep, indices per metric."""
    from bioimp import sensitivity

    spec = sensitivity.spec.load(args.spec)
    out = args.out or os.path.join("runs", spec.sweep.name)
    rundir.check_creatable(out)
    meta = sensitivity.run(
        spec,
        out,
        backend=args.backend,
        overwrite=args.overwrite,
        progress=not args.no_progress,
        plots=not args.no_plots,
    )
    print(
        f"{spec.sweep.name}: {spec.method}, {meta['samples']} samples x {meta['n_steps']} steps "
        f"on {meta['backend']} in {meta['evaluation_wall_s']:.1f} s"
    )
    index = sensitivity.methods.MAIN_INDEX[spec.method]
    table = meta["indices"]
    for metric, report in meta["metrics"].items():
        if report["status"] != "analysed":  # refused, or constant
            print(f"  {metric}: not analysed: {report['reason']}")
            continue
        names, values, confs = sensitivity.methods.select(table, metric, index)
        has_conf = spec.method != "local"
        rows = sorted(
            zip(names, values, confs if has_conf else [None] * len(names), strict=True),
            key=lambda r: -abs(r[1]),
        )
        shown = ", ".join(
            f"{p} {v:.3g}" + ("" if c is None else f" +- {c:.2g}") for p, v, c in rows
        )
        n = report["non_finite"]
        extra = f" ({n} diverged or failed, capped)" if n else ""
        print(f"  {metric} {index}{extra}: {shown}")
    for name in meta["files"]:
        print(f"wrote {os.path.join(out, name)}")
    return 0


def _cmd_fit(args: argparse.Namespace) -> int:
    """Fit gains by gradient descent through the closed loop; print before/after, write DIR."""
    from bioimp import fit

    spec = fit.spec.load(args.spec)
    out = args.out or os.path.join("runs", spec.name)
    rundir.check_creatable(out)
    meta = fit.run.run(
        spec,
        out,
        overwrite=args.overwrite,
        progress=not args.no_progress,
        plots=not args.no_plots,
    )
    ev = meta["evaluation"]
    here, total = meta["iterations_this_run"], meta["iterations"]
    resumed = f" ({total - here} resumed from the checkpoint)" if here < total else ""
    rate = meta["config_steps_per_s"]
    print(
        f"{spec.name}: {spec.starts} starts x {total} iterations{resumed} x "
        f"{meta['n_steps']} steps on {meta['environment']['device']}"
        + (
            f" in {meta['wall_s']:.1f} s (compile {meta['compile_s']:.1f} s), "
            f"{rate:,.0f} configuration-steps of gradient/s"
            if rate
            else ""
        )
    )
    precision = meta["environment"]["jax_precision"]
    for label in ("initial", "fitted"):
        c, m = ev[label]["mujoco"], ev[label][meta["backend"]]
        print(
            f"  {label:>7}: loss {m['loss']:.6g} ({meta['backend']} {precision}), "
            f"{c['loss']:.6g} (C float64); "
            f"rmse {c['rmse']:.4g} rad, effort {c['effort']:.4g} (N m)^2"
        )
    for name, value in meta["fitted_values"].items():
        print(f"  {name} = {value:.6g} (from {meta['initial_values'][name]:.6g})")
    if meta["no_gradient"]:
        print(
            "no gradient at any iteration (the loss is flat there, e.g. K clipped at K_min): "
            + ", ".join(meta["no_gradient"])
            + "; more starts spread over the bounds reach where it is not"
        )
    for name in fit.run.OWNED:
        if os.path.exists(os.path.join(out, name)):
            print(f"wrote {os.path.join(out, name)}")
    return 0


_VIDEO_EXTRA = "pip install 'bioimp[video]' and an OpenGL context: MUJOCO_GL=egl"


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be a positive number, got {text!r}"
        ) from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def _add_video_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--fps", type=_positive_float, default=30.0, help="video frames per second"
    )
    parser.add_argument(
        "--speed",
        type=_positive_float,
        default=1.0,
        help="simulated seconds per video second (default 1: real time)",
    )
    parser.add_argument(
        "--size", default="640x480", metavar="WxH", help="video size in pixels, even"
    )


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be a positive integer, got {text!r}"
        ) from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def _out_path(text: str) -> str:
    """An output path: not empty (an empty one would fall back to the default silently)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("must be a path, got an empty string")
    return text


def _file_path(text: str) -> str:
    """A file to write at the end of a long run: its directory must exist now."""
    text = _out_path(text)
    folder = os.path.dirname(os.path.abspath(text))
    if not os.path.isdir(folder):
        raise argparse.ArgumentTypeError(f"{folder} is not an existing directory")
    if os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"{text} is a directory, not a file")
    return text


class _Parser(argparse.ArgumentParser):
    """Bad arguments end as every bad input does: one ``error: ...`` line, exit status 2."""

    def error(self, message: str):
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


SPEC_BACKEND_HELP = (
    "physics backend (default: the spec's, else with a GPU chain for a serial-chain arm or "
    "mjx, else mujoco)"
)


def _add_run_options(
    command,
    replaces: str,
    *,
    out_required: bool = False,
    backend: str | None = None,
    progress: str | None = "no progress bar",
    plots: str | None = "do not draw the figures",
) -> None:
    """The options of a command that writes a run's output directory (`bioimp.rundir`):
    ``--out``, ``--overwrite`` (it replaces ``replaces``), and ``--backend``, ``--no-progress``
    and ``--no-plots`` where their help is given."""
    command.add_argument(
        "--out",
        type=_out_path,
        required=out_required,
        default=None,
        help="output directory (created if needed)"
        if out_required
        else "output directory (default: runs/<name>)",
    )
    if backend is not None:
        command.add_argument(
            "--backend", choices=("chain", "mjx", "mujoco"), default=None, help=backend
        )
    command.add_argument("--overwrite", action="store_true", help=f"replace {replaces}")
    if progress is not None:
        command.add_argument("--no-progress", action="store_true", help=progress)
    if plots is not None:
        command.add_argument("--no-plots", action="store_true", help=plots)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="bioimp", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"bioimp {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser(
        "demo", help="fit a DMP to a synthetic demonstration and roll it out"
    )
    demo.add_argument(
        "--robot", default="baxter_left", help="built-in robot or MJCF path"
    )
    demo.add_argument(
        "--duration", type=float, default=3.0, help="demonstration length, s"
    )
    demo.add_argument(
        "--n-basis", type=int, default=100, help="basis functions per joint"
    )
    demo.add_argument(
        "--backend",
        choices=("chain", "mjx", "mujoco"),
        default=None,
        help="physics backend (default: with a GPU chain for a serial-chain arm, else mjx; "
        "mujoco on a CPU)",
    )
    demo.set_defaults(func=_cmd_demo)
    from bioimp import bench as benchmarks

    bench = sub.add_parser("bench", help="controller-steps per second on each backend")
    bench.add_argument(
        "--batch",
        type=int,
        default=benchmarks.DEFAULT_BATCH,
        help="gain configurations (with --suite: of the C backend rows)",
    )
    bench.add_argument(
        "--steps",
        type=int,
        default=benchmarks.DEFAULT_STEPS,
        help="control steps (2000 = 1 s)",
    )
    bench.add_argument(
        "--backends",
        default=None,
        help="comma-separated: chain, mjx, mujoco, naive, physics (mujoco.batch steps "
        "alone, no controller), rollout (mujoco.rollout alone: the ceiling of mujoco); "
        "default all; with --suite the JAX backends (chain, mjx) the parts time, default mjx",
    )
    bench.add_argument(
        "--json",
        type=_file_path,
        default=None,
        help="also write the results to this JSON file",
    )
    bench.add_argument(
        "--suite",
        action="store_true",
        help="the GPU suite: compile cold/warm, MJX forward over --batches, gradients, "
        "memory, and the C backend at --batch on this host's CPUs",
    )
    bench.add_argument(
        "--batches",
        default=",".join(str(b) for b in benchmarks.SUITE_BATCHES),
        help="suite: MJX forward batch sizes",
    )
    bench.add_argument(
        "--grad-batch",
        type=int,
        default=benchmarks.GRAD_BATCH,
        help="suite: gradient batch",
    )
    bench.add_argument(
        "--variants",
        default="[]",
        help="suite: JSON list of extra simulate options, e.g. "
        '\'[{"unroll": 2}, {"static_indexing": "gathers"}, {"damping_solve": "mjx"}]\'',
    )
    bench.add_argument(
        "--parts",
        default=",".join(benchmarks.DEFAULT_PARTS),
        help="suite: which parts to run, comma-separated, from "
        + ",".join(benchmarks.SUITE_PARTS),
    )
    bench.add_argument(
        "--profile-dir",
        default=None,
        help="suite: where the profile part writes its traces (default: a temporary folder)",
    )
    bench.add_argument(
        "--profile-steps",
        type=int,
        default=benchmarks.PROFILE_STEPS,
        help=f"suite: steps of the profiled programs (default {benchmarks.PROFILE_STEPS})",
    )
    bench.add_argument(
        "--markdown",
        type=_file_path,
        default=None,
        help="suite: also write a markdown table",
    )
    bench.set_defaults(func=_cmd_bench)
    listing = sub.add_parser(
        "tasks", help="list the built-in tasks (the paper's experiments)"
    )
    listing.set_defaults(func=_cmd_tasks)
    rep = sub.add_parser(
        "reproduce",
        help="run a task with its published gains; write figure, profile table, metrics",
    )
    rep.add_argument(
        "task", help="built-in task (pouring, handover, sawing) or a task file"
    )
    _add_run_options(
        rep,
        "an earlier reproduction's files in --out",
        out_required=True,
        backend="physics backend (default: with a GPU chain for a serial-chain arm, else "
        "mjx; mujoco on a CPU)",
        progress=None,
        plots=None,
    )
    rep.add_argument(
        "--mismatch",
        default=None,
        metavar="KEY=VALUE,...",
        help="simulate an arm that differs from the model the controller compensates with: "
        "mass_scale (every link's mass and inertia), damping (N m s/rad), armature (kg m^2), "
        "friction (N m, smooth Coulomb), payload_mass (kg at the hand), e.g. "
        "mass_scale=1.2,payload_mass=0.5",
    )
    rep.add_argument(
        "--video",
        action="store_true",
        help="also write video.mp4 (the arm, its reference ghost, K per joint, the end-point "
        f"stiffness ellipsoid, the external force) and frames.png (needs {_VIDEO_EXTRA})",
    )
    _add_video_options(rep)
    rep.set_defaults(func=_cmd_reproduce)
    sw = sub.add_parser(
        "sweep", help="run a sweep spec (TOML); resumes an interrupted one"
    )
    sw.add_argument("spec", help="sweep spec, e.g. sweeps/quickstart.toml")
    _add_run_options(
        sw,
        "the earlier results of a sweep directory (only the files a sweep wrote)",
        backend=SPEC_BACKEND_HELP,
        plots="do not write the plots",
    )
    sw.add_argument(
        "--chunk-size",
        type=_positive_int,
        default=None,
        help="configurations per call (a resume may use another)",
    )
    sw.add_argument(
        "--ray",
        action="store_true",
        help="run the chunks as Ray tasks on a local Ray instance (or --ray-address)",
    )
    sw.add_argument(
        "--ray-address",
        default=None,
        metavar="ADDRESS",
        help="run the chunks on the Ray cluster at host:port, ray://host:port or auto",
    )
    sw.add_argument(
        "--top",
        type=_positive_int,
        default=5,
        help="how many best configurations to print",
    )
    sw.set_defaults(func=_cmd_sweep)
    ft = sub.add_parser(
        "fit",
        help="fit gains by gradient descent through the closed loop (a fit spec, TOML)",
    )
    ft.add_argument("spec", help="fit spec, e.g. fits/pouring.toml")
    _add_run_options(ft, "an earlier fit in --out", progress="no line per iteration")
    ft.set_defaults(func=_cmd_fit)
    se = sub.add_parser(
        "sensitivity",
        help="sensitivity of the metrics to gains, conditions and plant (Morris, Sobol, "
        "DGSM, local elasticities)",
    )
    se.add_argument("spec", help="sensitivity spec, e.g. studies/pouring_morris.toml")
    _add_run_options(se, "an earlier study in --out", backend=SPEC_BACKEND_HELP)
    se.set_defaults(func=_cmd_sensitivity)
    pl = sub.add_parser(
        "plot", help="figures of a finished sweep: Pareto, responses, heatmaps"
    )
    pl.add_argument("out", help="a sweep's output directory (or a fit's, with --video)")
    pl.add_argument(
        "--video",
        default=None,
        metavar="CONFIG_ID|best|before|after",
        help="instead of the figures, a video of one configuration of the sweep (its id, or "
        "best), or of a fit's initial (before) or fitted (after) gains, simulated again on "
        "the C backend: OUT/plots/video-ID.mp4 and frames-ID.png, or OUT/before.mp4 and "
        f"before-frames.png (needs {_VIDEO_EXTRA})",
    )
    _add_video_options(pl)
    pl.set_defaults(func=_cmd_plot)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run a command; exit status 0, 2 for bad input, 1 when the file system refuses a read or
    write (a full disk, permissions), 130 when interrupted."""
    args = build_parser().parse_args(argv)
    errors.clear_stop()
    try:  # SIGTERM (a scheduler, kill) ends a run as Ctrl-C does
        previous = {s: signal.signal(s, errors.request_stop) for s in STOP_SIGNALS}
    except ValueError:  # not the main thread: leave the signals alone
        previous = None
    unraisable = sys.unraisablehook
    sys.unraisablehook = errors.ignore_lost_interrupts(unraisable)
    try:
        return args.func(args)
    except BioimpError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        print(f"interrupted{': ' + str(err) if str(err) else ''}", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `bioimp ... | head`: stop quietly, as Unix tools do
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except OSError as err:  # the machine's refusal, not a bug: say which file and why
        where = f"{err.filename}: " if err.filename else ""
        print(f"error: {where}{err.strerror or err}", file=sys.stderr)
        return 1
    finally:
        sys.unraisablehook = unraisable
        for s, handler in (previous or {}).items():
            signal.signal(s, handler)


if __name__ == "__main__":
    sys.exit(main())
