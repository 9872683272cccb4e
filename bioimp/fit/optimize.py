"""Gradient descent on gains through the differentiable closed loop (MJX), many starts at once.

Every start is a configuration of one batched `bioimp.simulate` call: the loss of each start is
independent of the others, so the gradient of their sum is each start's own gradient, and one
compiled gradient advances all starts in a step (reverse or forward mode, `bioimp.fit.problem.Problem.gradient`),
the starts split over the local devices as a sweep's chunk is. The optimiser is any optax
transformation, applied element-wise per start; gradients are clipped per start. A start whose
loss or gradient goes non-finite is frozen where it was and reported; the run stops early once the
best loss has not improved for ``patience`` iterations. What a step evaluates is
`bioimp.fit.problem`; an optimiser by name (with its arguments
and schedule checked) is `bioimp.fit.optimizers`; the state the loop carries between iterations,
and what a checkpoint holds, is `bioimp.fit.state`.

Zero gradients: where a joint's stiffness stays clipped at K_min (Eq. 22's clip saturated), the
loss is locally flat in that joint's beta (and in a, b for the law's increment): the gradient is
exactly zero, and no descent moves the parameter. The fit records, per parameter, how many
iterations its gradient was exactly zero on every running start, and names the parameters that
never had one (`FitResult.no_gradient`). Multi-start is the remedy offered: starts spread over the
bounds (random in each parameter's scale) reach regions where the clip is inactive.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bioimp import _checks, _xla, errors
from bioimp.errors import BioimpError
from bioimp.fit import bounds
from bioimp.fit.problem import Problem, _check_init
from bioimp.fit.state import LoopState
from bioimp.sim import _devices, _programs


@dataclasses.dataclass
class FitResult:
    """Attributes:
    values: (S, P) each start's best values (lowest loss seen), in the bounds.
    losses: (S,) those losses.
    best: the index of the best start.
    history_blocks: one dict of (S,) columns per iteration: iteration, start, loss, frozen,
      metrics, values, gradient per parameter, gradient norm, seconds since the fit began.
    history: the same as one dict per (iteration, start) (built when asked for).
    no_gradient: the parameters whose gradient was exactly zero at every iteration.
    zero_gradient_iterations: name -> iterations with an exactly zero gradient.
    frozen: start -> the iteration it was frozen at (non-finite loss or gradient).
    iterations: iterations run, resumed ones included; stopped_early: whether the plateau rule
      stopped them.
    compile_s, wall_s: the first step's time (with the compile), the loop's, in this call.
    config_steps: configuration-steps of gradient computed in this call.
    iterations_here: the iterations computed in this call (not resumed).
    """

    values: np.ndarray
    losses: np.ndarray
    best: int
    history_blocks: list
    no_gradient: list
    zero_gradient_iterations: dict
    frozen: dict
    iterations: int
    stopped_early: bool
    compile_s: float
    wall_s: float
    config_steps: int
    iterations_here: int = 0

    def columns(self) -> dict:
        """The whole history as columns, iteration by iteration."""
        if not self.history_blocks:
            return {}
        keys = self.history_blocks[0]
        return {k: np.concatenate([b[k] for b in self.history_blocks]) for k in keys}

    @property
    def history(self) -> list:
        cols = self.columns()
        n = len(next(iter(cols.values()))) if cols else 0
        return [{k: v[i].item() for k, v in cols.items()} for i in range(n)]


def fit(
    problem: Problem,
    init: np.ndarray,
    *,
    iterations: int = 100,
    optimizer: optax.GradientTransformation | None = None,
    clip: float | None = None,
    patience: int | None = None,
    min_delta: float = 1e-6,
    callback=None,
    resume: dict | None = None,
    checkpoint=None,
) -> FitResult:
    """Minimise the loss from each row of ``init`` ((S, P) values inside the bounds).

    Args:
      problem: what is evaluated.
      init: the starting values, one row per start.
      iterations: the most optimiser steps.
      optimizer: an optax transformation (default Adam, learning rate 0.1 in z).
      clip: clip each start's gradient (in z) to this norm; None for no clipping.
      patience: stop when the best loss has not dropped by ``min_delta`` (relative) for this
        many iterations; None runs every iteration.
      callback: called with (iteration, losses (S,), grad norms (S,)) after each step.
      resume: a state ``checkpoint`` was given earlier: the loop goes on from it (the same
        problem, starts and optimiser), and the result is the one an unbroken run gives.
      checkpoint: called with the loop's state (plain numpy and Python values) after every
        iteration; a caller saves it to resume from.

    Returns:
      A `FitResult`.
    """
    if not (_checks.is_integer(iterations) and iterations >= 1):
        raise BioimpError(f"iterations: must be a positive integer, got {iterations!r}")
    iterations = int(iterations)
    if clip is not None and not (_checks.is_number(clip) and clip > 0):
        raise BioimpError(f"clip: must be a number > 0 or None, got {clip!r}")
    if patience is not None and not (_checks.is_integer(patience) and patience >= 1):
        raise BioimpError(
            f"patience: must be an integer >= 1 or None, got {patience!r}"
        )
    if not (_checks.is_number(min_delta) and min_delta >= 0):
        raise BioimpError(f"min_delta: must be a number >= 0, got {min_delta!r}")
    _check_init(problem, init)
    optimizer = optimizer or optax.adam(0.1)
    z = jnp.asarray(
        bounds.to_z(problem.fit_params, np.asarray(init, float)), _xla.mjx_dtype()
    )
    names = problem.names
    if resume is None:
        loop = LoopState.start(z, optimizer.init(z), init, names)
    else:
        loop = LoopState.resumed(resume, optimizer.init(z))
    n_starts = len(loop.best_loss)
    first, elapsed0 = loop.iteration, loop.elapsed_s
    value_bounds = (
        np.array([p.lo for p in problem.fit_params]),
        np.array([p.hi for p in problem.fit_params]),
    )
    launch = _launcher(problem, optimizer, clip, n_starts)
    running_dev = jnp.asarray(loop.running())
    if _devices.count() == 1:
        # committed to the device, as the update's outputs are: fresh (uncommitted) inputs
        # at the first iteration and committed ones after would compile it twice
        loop.z, loop.opt_state, running_dev = jax.device_put(
            (loop.z, loop.opt_state, running_dev), jax.devices()[0]
        )
    compile_s, t0, stopped = 0.0, time.perf_counter(), False
    # Iteration i+1 is dispatched before the host reads iteration i's results: the device never
    # waits for the bookkeeping below (the update and the freeze run on the device, `_launcher`).
    # A stop decided at i discards i+1's results unread; a checkpoint holds i's update.
    pending = (
        launch(loop.z, loop.opt_state, running_dev) if first < iterations else None
    )
    it = first - 1
    for it in range(first, iterations):
        errors.check_stop()  # a Ctrl-C whose exception was lost (`bioimp.errors`)
        (per_start, metrics, values, grad), z_next, state_next, running_dev = pending
        pending = (
            launch(z_next, state_next, running_dev) if it + 1 < iterations else None
        )
        outputs = (
            np.asarray(per_start),
            {k: np.asarray(v) for k, v in metrics.items()},
            np.asarray(values),
            np.asarray(grad),
        )
        if it == first:
            compile_s = time.perf_counter() - t0
        elapsed = elapsed0 + time.perf_counter() - t0  # the compile included
        verdict = loop.record(it, outputs, names, value_bounds, elapsed, min_delta)
        if verdict == "all frozen":
            if it == 0:
                raise BioimpError(
                    "fit: the loss or its gradient is not finite at the start for every "
                    "start (the closed loop diverges there); narrow the bounds"
                )
            break
        if callback is not None:
            callback(it, outputs[0], np.linalg.norm(outputs[3], axis=1))
        if verdict == "no progress" and patience is not None and loop.since >= patience:
            stopped = True
            break
        loop.iteration, loop.z, loop.opt_state = it + 1, z_next, state_next
        if checkpoint is not None:
            checkpoint(loop.to_checkpoint())
    wall = time.perf_counter() - t0
    n_iter = it + 1
    done_here = n_iter - first
    return FitResult(
        values=loop.best_values,
        losses=loop.best_loss,
        best=int(np.argmin(loop.best_loss)),
        history_blocks=loop.history,
        no_gradient=[n for n in names if loop.zero_iters[n] == n_iter],
        zero_gradient_iterations=loop.zero_iters,
        frozen=loop.frozen,
        iterations=n_iter,
        stopped_early=stopped,
        compile_s=compile_s,
        wall_s=wall,
        config_steps=n_starts * problem.n_steps * done_here,
        iterations_here=done_here,
    )


def _launcher(problem: Problem, optimizer, clip, n_starts: int):
    """``launch(z, state, running)``: one iteration dispatched without waiting for it, as
    ``((losses, metrics, values, grad), z', state', running')``: the step (`Problem.step`) on
    the padded starts, then on the device the freeze (a start whose loss or gradient is not
    finite stops for good), the per-start clip and the optax update of the running starts."""

    @jax.jit
    def apply(z, state, grad, per_start, running):
        running = (
            running & jnp.isfinite(per_start) & jnp.all(jnp.isfinite(grad), axis=1)
        )
        g = jnp.where(running[:, None], grad, 0.0)
        if clip is not None:
            norm = jnp.linalg.norm(g, axis=1)
            g = g * jnp.minimum(1.0, clip / jnp.maximum(norm, 1e-30))[:, None]
        updates, state = optimizer.update(g, state, z)
        z = jnp.where(running[:, None], optax.apply_updates(z, updates), z)
        return z, state, running

    compiling = []  # the update's compile in a thread, joined before its first call

    def launch(z, state, running):
        if not compiling and _devices.count() == 1:
            compiling.append(_compile_aside(apply, z, state, running))
        (_, (per_start, metrics, values)), grad = problem.step(_on_devices(z))
        cut = lambda a: a[:n_starts]
        per_start, grad, values = cut(per_start), cut(grad), cut(values)
        metrics = {k: cut(v) for k, v in metrics.items()}
        if compiling:
            compiling[0].join()
        return (per_start, metrics, values, grad), *apply(
            z, state, grad, per_start, running
        )

    return launch


def _compile_aside(apply, z, state, running) -> threading.Thread:
    """The update compiled in a thread for the step's outputs as they will come (the starts'
    shape, dtype and device), while the step traces and compiles: XLA's compile releases the
    GIL, and the update's first call then finds it compiled. Where the caller's thread has its
    own setting of what a trace depends on (``with jax.enable_x64(True)``, say), which the new
    thread would not see, or whatever else goes wrong there, the compile is left to that call."""
    like = lambda shape: jax.ShapeDtypeStruct(shape, z.dtype, sharding=z.sharding)
    settings = {name: getattr(jax.config, name) for name in _programs.TRACE_SETTINGS}

    def compile_update():
        here = {name: getattr(jax.config, name) for name in _programs.TRACE_SETTINGS}
        if here != settings:
            return
        try:
            apply.lower(z, state, like(z.shape), like(z.shape[:1]), running).compile()
        except Exception:  # noqa: BLE001 - the first call compiles it instead
            pass

    thread = threading.Thread(target=compile_update, name="bioimp-update", daemon=True)
    thread.start()
    return thread


def _on_devices(z):
    """The starts padded (with copies of the first) to a multiple of the local devices and
    split over them; the caller keeps the first ``len(z)`` rows of what comes back."""
    n = _devices.padded(len(z))
    if n > len(z):
        z = jnp.concatenate([z, jnp.broadcast_to(z[:1], (n - len(z),) + z.shape[1:])])
    return _devices.shard(z)
