"""A fit's output directory (`bioimp fit SPEC --out DIR`).

    OUT/fit.json         spec, hash, versions, device, timings, gradient report, and the best
                         start's initial and fitted gains re-evaluated by the forward simulator on
                         MJX (as fitted: float32, or float64 under JAX_ENABLE_X64) and on the C
                         engine (float64)
    OUT/fitted.toml      the best start's gains, with the spec's own [fixed] ones, as a [fixed]
                         table (the same lines serve a task file's [gains])
    OUT/history.parquet  one row per iteration and start: loss, metrics, values, gradients, and
                         the seconds since the fit began (its compile included)
    OUT/loss.png         loss against iteration, every start
    OUT/before.png, OUT/after.png   the task's reproduction figure with the initial and the
                         fitted gains (the layout of the paper's Figs. 3-5)
    OUT/spec.toml        the spec as given (a relative task path written as an absolute one)

The step compiles into JAX's persistent compilation cache, as a sweep's chunks do
(`bioimp.enable_compilation_cache`: a directory already set is kept, else ``$BIOIMP_CACHE_DIR`` or
``~/.cache/bioimp/jax``), so a later fit of the same problem (task, parameters, starts, horizon,
gradient mode; any values, bounds or optimiser) reads its compile from there.

The directory rules are every run's (`bioimp.rundir`): a directory is used only if it holds
nothing but a fit's files, and one that holds a finished fit (fit.json) only with ``overwrite``;
only the files above are replaced; one writer at a time; every file is written atomically. While
a fit runs, OUT/checkpoint.npz holds the loop's state after every ``checkpoint_every``
iterations (the spec's key, default 1; with the spec's hash and a checksum; it holds the whole
history, so fits of thousands of starts save every few iterations); rerunning an interrupted fit
goes on from it, and gives what an unbroken run gives. The checkpoint is arrays and JSON
(`bioimp.fit.checkpoint`), read without unpickling, so a file planted in a shared directory
cannot run code; a ``checkpoint.pkl`` (a pickle) is refused unread. A temporary file a killed
write left (``.NAME.<random>.tmp`` of a file above) is the fit's own and is removed when it runs
again.
"""

from __future__ import annotations

import dataclasses
import io
import os
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bioimp import _fields as fields
from bioimp import _xla, provenance, rundir
from bioimp.errors import BioimpError, Interrupted
from bioimp.fit import checkpoint, optimize
from bioimp.fit import problem as problem_mod
from bioimp.fit.spec import (
    FitSpec,
    clamped_starts,
    initial_values,
    loop_options,
    seeded_starts,
)

CHECKPOINT = (
    "checkpoint.npz"  # the loop's state after each iteration, until the fit ends
)
PICKLED = "checkpoint.pkl"  # a pickle: never unpickled (it could run code), so refused
OWNED = (
    CHECKPOINT,
    "fit.json",
    "fitted.toml",
    "history.parquet",
    "loss.png",
    "before.png",
    "after.png",
    "spec.toml",
    # `bioimp plot OUT --video before|after`
    "before.mp4",
    "after.mp4",
    "before-frames.png",
    "after-frames.png",
)
LAYOUT = rundir.Layout("fit", OWNED, finished="fit.json")


def problem_of(spec: FitSpec) -> problem_mod.Problem:
    task = spec.loaded_task
    if spec.duration is not None:
        n = round(spec.duration * task.control_rate)
    else:
        n = task.n_steps
    return problem_mod.Problem(
        task,
        spec.parameters,
        spec.fixed,
        spec.loss,
        n,
        gradient=spec.gradient,
        truncate_every=spec.truncate_every,
        robust=spec.robust,
    )


def _check_dir(out_dir: str, overwrite: bool) -> None:
    if os.path.isfile(os.path.join(out_dir, PICKLED)):
        raise BioimpError(
            f"out: {os.path.join(out_dir, PICKLED)} is a pickle, which bioimp never loads: "
            "unpickling a file can run any code in it. A fit checkpoints to "
            f"{CHECKPOINT}; delete the pickle to start this fit over, or use another --out"
        )
    rundir.check(out_dir, LAYOUT, overwrite)


def fitted_fields(problem: problem_mod.Problem, values: np.ndarray) -> dict:
    """The gain fields the fitted parameters set, for one start ((P,) values): name -> float or
    per-joint list."""
    gains = problem_mod.gains_for(problem, values[None, :])
    out = {}
    for p in problem.fit_params:
        value = np.asarray(getattr(gains, p.param.target))[0]
        out[p.param.target] = value.tolist() if value.ndim else float(value)
    return out


def fitted_toml(spec: FitSpec, meta: dict, fitted: dict) -> str:
    """OUT/fitted.toml: the fitted gain fields over the spec's own [fixed] ones, so that the
    table alone gives the gains the fit evaluated."""
    return (
        f"# bioimp fit {spec.name} (spec hash {meta['spec_hash']}): best of {spec.starts} "
        f"starts, loss {meta['loss']['initial']:.6g} -> {meta['loss']['fitted']:.6g}\n"
        "# a sweep spec's [fixed] table (the fit's own [fixed] gains included); the same "
        "lines serve a task file's [gains]\n"
        "[fixed]\n" + _toml_lines({**spec.fixed, **fitted})
    )


def _toml_lines(fields: dict) -> str:
    def fmt(v):
        return (
            "[" + ", ".join(f"{x:.10g}" for x in v) + "]"
            if isinstance(v, list)
            else f"{v:.10g}"
        )

    return "".join(f"{k} = {fmt(v)}\n" for k, v in fields.items())


def run(
    spec: FitSpec,
    out_dir,
    *,
    overwrite: bool = False,
    progress: bool = True,
    plots: bool = True,
    log=None,
) -> dict:
    """Fit, then write the directory above; returns what fit.json holds.

    Raises:
      BioimpError: a refused directory or bad input, before any compute or file.
    """
    out_dir = os.path.abspath(os.fspath(out_dir))
    log = log or (lambda message: print(message, file=sys.stderr, flush=True))
    _check_dir(out_dir, overwrite)
    problem = problem_of(spec)
    init = initial_values(spec)
    seeded = seeded_starts(spec)
    if seeded is not None:
        rest = [n for n in problem.names if n not in seeded["parameters"]]
        log(
            f"{seeded['starts']} of {spec.starts} starts from the best rows of {spec.init} "
            f"for {', '.join(seeded['parameters'])}"
            + (f"; {', '.join(rest)} drawn at random" if rest else "")
            + ("; the other starts at random" if seeded["starts"] < spec.starts else "")
        )
        for name, n in clamped_starts(spec).items():
            log(
                f"{n} of those rows lie on or beyond a bound of {name}: those starts begin "
                "at the bound, where the fit barely moves them; widen the bounds to let them in"
            )
    created = rundir.make(out_dir)
    try:
        with rundir.Lock(out_dir, "fit"):
            _check_dir(out_dir, overwrite)
            return _run_locked(
                spec,
                problem,
                (init, seeded),
                out_dir,
                overwrite,
                progress,
                plots,
                log,
            )
    except (
        BioimpError,
        KeyboardInterrupt,
    ):  # refused, or stopped before anything was kept
        rundir.remove_made(created)
        raise


def _run_locked(spec, problem, starts, out_dir, overwrite, progress, plots, log):
    init, seeded = starts  # the starting values, and what the init sweep gave them
    started = rundir.now()
    # as a sweep's: the step's compile (most of a fit's wait for its first iteration on a
    # GPU) is kept for the next fit of the same problem, whatever its values and optimiser
    _xla.ensure_compilation_cache()

    def report(it, losses, norms):
        if progress:
            finite = losses[np.isfinite(losses)]
            print(
                f"{spec.name}: iteration {it + 1}/{spec.iterations}, best loss "
                f"{np.min(finite) if finite.size else float('nan'):.6g}, median "
                f"{np.median(finite) if finite.size else float('nan'):.6g}, gradient norm "
                f"{np.median(norms):.3g}",
                file=sys.stderr,
                flush=True,
            )

    path = os.path.join(out_dir, CHECKPOINT)
    # `_check_dir` found only a fit's own files: a killed write's temporary ones go now, and
    # with overwrite the earlier fit's too
    rundir.remove_temporary(out_dir, LAYOUT)
    if overwrite:
        rundir.remove_files(out_dir, LAYOUT)
    resume = _read_checkpoint(path, spec, log, shape=np.shape(init))
    done = [0 if resume is None else resume["iteration"]]
    if resume is not None:  # when the fit itself began, not this run of it
        started = resume.get("started", started)

    def save(state):
        if state["iteration"] % spec.checkpoint_every == 0:
            _write_checkpoint(path, spec, {**state, "started": started})
            done[0] = state["iteration"]

    try:
        result = optimize.fit(
            problem,
            init,
            **loop_options(spec),
            callback=report,
            resume=resume,
            checkpoint=save,
        )
    except KeyboardInterrupt:
        if done[0] == 0:
            raise Interrupted(
                f"stopped before the first checkpoint (every {spec.checkpoint_every} "
                "iterations): nothing is saved; run the same command again to start over"
            ) from None
        raise Interrupted(
            f"{done[0]} of {spec.iterations} iterations are saved in {path}; run the same "
            "command again to go on"
        ) from None
    best = result.best
    evaluation = {}
    for label, values in (
        ("initial", init[best : best + 1]),
        ("fitted", result.values[best : best + 1]),
    ):
        evaluation[label] = {
            backend: {
                k: np.asarray(v)[0]
                for k, v in problem_mod.evaluate(problem, values, backend).items()
            }
            for backend in (problem.backend, "mujoco")
        }
    fitted = fitted_fields(problem, result.values[best])
    history = result.columns()
    first = (history["iteration"] == 0) & (history["start"] == best)
    here = result.iterations_here
    meta = {
        "status": "complete",
        "spec_hash": spec.hash(),
        "spec": spec.to_json(),
        "inputs": spec.inputs,
        "seed": spec.seed,
        "task": problem.task.settings(),
        "n_steps": problem.n_steps,
        "backend": problem.backend,  # the fit's; the evaluation adds the C engine
        "started": started,
        "ended": rundir.now(),
        "iterations": result.iterations,
        "stopped_early": result.stopped_early,
        "best_start": best,
        "initial_values": dict(zip(problem.names, map(float, init[best]), strict=True)),
        "initial_values_from_sweep": seeded,
        "fitted_values": dict(
            zip(problem.names, map(float, result.values[best]), strict=True)
        ),
        "fitted_gains": fitted,
        # both as the fit's own program computed them (the evaluation below re-runs both
        # with the forward simulator, on the fit's backend and on the C engine)
        "loss": {
            "initial": float(history["loss"][first][0]),
            "fitted": float(result.losses[best]),
        },
        "evaluation": evaluation,
        "no_gradient": result.no_gradient,
        "zero_gradient_iterations": result.zero_gradient_iterations,
        "frozen_starts": {str(k): v for k, v in result.frozen.items()},
        "compile_s": result.compile_s,
        "wall_s": result.wall_s,
        "config_steps": result.config_steps,
        "config_steps_per_s": result.config_steps / result.wall_s
        if result.wall_s and result.config_steps
        else None,
        "iterations_this_run": here,  # the others were resumed from the checkpoint
        "config_steps_per_s_after_compile": (
            result.config_steps * (here - 1) / here / (result.wall_s - result.compile_s)
            if here > 1 and result.wall_s > result.compile_s
            else None
        ),
        "environment": provenance.environment(),
    }
    if spec.text:
        copy = fields.spec_copy(spec.text, {"task": spec.task, "init": spec.init})
        provenance.write_text(os.path.join(out_dir, "spec.toml"), copy)
    table = pa.table(history)
    buffer = io.BytesIO()
    pq.write_table(table, buffer)
    provenance.write_bytes(os.path.join(out_dir, "history.parquet"), buffer.getvalue())
    provenance.write_text(
        os.path.join(out_dir, "fitted.toml"), fitted_toml(spec, meta, fitted)
    )
    if plots:
        # matplotlib is imported here, after the loop, not before a fit's first iteration
        from bioimp import figures, reproduce

        _loss_plot(table, spec, os.path.join(out_dir, "loss.png"))
        for label, values in (("before", init[best]), ("after", result.values[best])):
            gains = {
                **problem.task.gains,
                **spec.fixed,
                **fitted_fields(problem, values),
            }
            task = dataclasses.replace(problem.task, gains=gains)
            if problem.n_steps != task.n_steps:
                task = _shortened(task, problem.n_steps)
            fig = figures.reproduction(reproduce.run(task, backend="mujoco"))
            figures.save(fig, os.path.join(out_dir, f"{label}.png"))
    provenance.write_json(os.path.join(out_dir, "fit.json"), meta)
    if os.path.exists(path):
        os.unlink(path)  # finished: fit.json and history.parquet hold everything
    return meta


def _identity(spec: FitSpec) -> dict:
    return {"spec_hash": spec.hash(), "precision": _xla.jax_precision()}


def _write_checkpoint(path: str, spec: FitSpec, state: dict) -> None:
    checkpoint.write(path, state, _identity(spec))


def _read_checkpoint(path: str, spec: FitSpec, log, shape=None) -> dict | None:
    """The saved loop state of an interrupted run of this spec, verified, or None; a damaged
    one (torn, edited, or of the wrong ``shape``, (starts, parameters)) is said and removed.

    Raises:
      BioimpError: the checkpoint belongs to another spec or precision (the directory is left
        alone).
    """
    if not os.path.lexists(path):
        return None
    try:
        state, identity = checkpoint.read(path)
        if shape is not None:
            checkpoint.check_state(state, *shape)
    except checkpoint.Damaged as why:
        log(f"{path} is damaged ({why}); starting the fit from the beginning")
        os.unlink(path)
        return None
    precision = _xla.jax_precision()
    if identity.get("precision", "float32") != precision:
        raise BioimpError(
            f"out: {path} is an interrupted fit in {identity.get('precision', 'float32')}, "
            f"and JAX runs in {precision} (JAX_ENABLE_X64); resume it as it was run, or use "
            "another --out"
        )
    if identity.get("spec_hash") != spec.hash():
        raise BioimpError(
            f"out: {path} is an interrupted fit of another spec (hash "
            f"{identity.get('spec_hash')}, this one is {spec.hash()}); use another --out"
        )
    log(f"resuming {spec.name} after iteration {state['iteration']} ({path})")
    return state


def _shortened(task, n_steps: int):
    force = None if task.force is None else task.force[:n_steps]
    return dataclasses.replace(task, duration=n_steps / task.control_rate, force=force)


def _loss_plot(table: pa.Table, spec: FitSpec, path: str) -> str:
    from bioimp import figures

    plt = figures.plt
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    it = table["iteration"].to_numpy()
    start = table["start"].to_numpy()
    value = table["loss"].to_numpy()
    for s in np.unique(start):
        sel = start == s
        ax.plot(it[sel], value[sel], lw=1, alpha=0.7)
    ax.set_yscale("log" if np.all(value[np.isfinite(value)] > 0) else "linear")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.set_title(
        f"{spec.name}: loss of each of {len(np.unique(start))} starts", fontsize=10
    )
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return figures.save(fig, path)
