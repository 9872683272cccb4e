"""A fit's problem: what is evaluated and differentiated for each start.

`Problem` names the task, the fitted parameters with their bounds, the fixed gains, the loss's
weights, the horizon, the backend and the gradient's mode; `Problem.step` is its compiled
``value_and_grad`` of the summed loss over the starts (reverse or forward mode), one batched
`bioimp.simulate` call a step. `evaluate` runs the forward simulator on values (a JAX backend or
the C engine), and `gains_for` gives the gains they stand for. The loop that descends on it is
`bioimp.fit.optimize`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import re

import jax
import jax.numpy as jnp
import numpy as np

from bioimp import _checks, _fields, _xla, adaptation, dmp, params, robots, sim
from bioimp.errors import BioimpError
from bioimp.fit import bounds, loss
from bioimp.fit import robust as robust_mod
from bioimp.sim import _programs

GRADIENTS = ("reverse", "forward")


@dataclasses.dataclass(frozen=True)
class Problem:
    """What a fit evaluates: a task's model and reference, the fixed gains, the fitted
    parameters, the loss weights and the horizon; with ``robust``, each start's loss is
    aggregated over a fixed sample of plants (`bioimp.fit.robust`). ``backend`` is the JAX
    backend the loss and its gradient run on (`bioimp.sim.JAX_BACKENDS`; default
    `bioimp.sim.jax_backend` of the task's model: the chain backend where it runs it)."""

    task: object
    fit_params: tuple
    fixed: dict
    weights: dict
    n_steps: int
    gradient: str = "reverse"
    truncate_every: int | None = None
    robust: object = None  # a `bioimp.fit.robust.Robust`: the loss over sampled plants
    backend: str | None = None

    def __post_init__(self):
        if self.backend is not None and self.backend not in sim.JAX_BACKENDS:
            raise BioimpError(
                f"backend: a fit differentiates through a JAX backend, one of "
                f"{', '.join(sim.JAX_BACKENDS)}; got {self.backend!r}"
            )
        model = self.task.model()
        backend = self.backend or sim.jax_backend(model)
        object.__setattr__(self, "backend", sim.check_backend(backend, model))
        _checks.choice(self.gradient, GRADIENTS, "gradient")
        fit_params = tuple(self.fit_params)
        if not fit_params or not all(
            isinstance(p, bounds.FitParam) for p in fit_params
        ):
            raise BioimpError(
                "fit_params: must be a non-empty sequence of bioimp.fit.FitParam, e.g. "
                'FitParam(params.parse("alpha.S0", joint_names), 1.0, 20.0, "log")'
            )
        object.__setattr__(self, "fit_params", fit_params)
        params.refuse_overlaps(
            ((f"fit_params.{p.name}", p.param) for p in fit_params), self.fixed
        )
        _fields.check_gain_names(self.fixed)
        n_task = self.task.n_steps
        if not (_checks.is_integer(self.n_steps) and 1 <= self.n_steps <= n_task):
            raise BioimpError(
                f"n_steps: must be an integer in [1, {n_task}] (the task's length), got "
                f"{self.n_steps!r}"
            )
        # the terms left out take `loss.weights`' defaults; each one checked
        object.__setattr__(self, "weights", loss.weights(self.weights))
        _check_corners(self)

    @functools.cached_property
    def task_reference(self):
        """The task's reference (`bioimp.tasks.Task.reference`: a DMP fit), fitted once for
        every simulation of the problem."""
        return self.task.reference()

    @functools.cached_property
    def reference(self):
        """What every simulation of the problem tracks: the task's DMP (`task_reference`)
        rolled out once over the horizon in float64 on the host (`bioimp.dmp.rollout_f64`,
        the integration `bioimp.simulate` runs in its program), as an (angles, velocities)
        pair; or the task's posture.

        Rolled out once, the reference is a constant of the step rather than a pass of it: the
        step's program neither compiles nor runs the DMP's integration (each iteration would
        repeat the same 10,000 steps of it), and the C engine's evaluations read the same
        float64 values."""
        ref = self.task_reference
        if not isinstance(ref, dmp.DMPParams):
            return ref
        return dmp.rollout_f64(ref, self.n_steps, float(self.task.model().opt.timestep))

    @functools.cached_property
    def task_wrench(self):
        """The task's external wrench (`bioimp.tasks.Task.wrench`), built once."""
        return self.task.wrench()

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.fit_params]

    @functools.cached_property
    def step(self):
        """The compiled ``value_and_grad`` of the summed loss, built once per problem.

        Where a compilation cache is set, the traced step is kept on disk beside it
        (`bioimp.sim._programs`, under `_step_identity` with the starts' shape, the versions,
        the device and bioimp's sources), as `bioimp.simulate` keeps its programs: a later
        process's fit of the same problem, whatever its starting values, optimiser or
        iterations, reads the step back instead of tracing it, and its compile is a hit in
        the compilation cache."""
        jitted = jax.jit(_setup(self))
        loaded = {}  # the program read in this process

        def step(z):
            if _programs.usable((z,)):
                return _programs.call(jitted, _step_identity(self), (z,), loaded)
            return jitted(z)

        return step


def _step_identity(problem: Problem) -> str:
    """A digest of everything `Problem.step` depends on besides the starts' shape: the values
    it closes over (the model's content, the reference, the wrench and the sampled plants,
    the task's and the fixed gains), the fitted parameters with their bounds and scales, the
    loss weights, the horizon, the gradient's mode and truncation, the backend and the loop
    the chain backend runs (`_kernel`)."""
    model, reference, wrench, plants = _scene(problem, np.float64, np)

    def arrays(tree):
        leaves, structure = jax.tree_util.tree_flatten(tree)
        digest = hashlib.sha256(str(structure).encode())
        for a in map(np.asarray, leaves):
            digest.update(f"{a.dtype}{a.shape}".encode())
            digest.update(np.ascontiguousarray(a).tobytes())
        return digest.hexdigest()

    robust = problem.robust
    parts = {
        "model": robots.content_sha256(model),
        "reference": arrays(reference),
        "wrench": arrays(wrench),
        "plants": arrays(plants),
        "robust": None
        if robust is None
        else [robust.aggregate, robust.cvar_alpha, robust.n_plants],
        "gains": arrays({**problem.task.gains, **problem.fixed}),
        "parameters": [
            [repr(p.param), p.lo, p.hi, p.scale] for p in problem.fit_params
        ],
        "weights": problem.weights,
        "n_steps": problem.n_steps,
        "gradient": problem.gradient,
        "truncate_every": problem.truncate_every,
        "backend": problem.backend,
        "kernel": _kernel(problem),
    }
    return hashlib.sha256(
        json.dumps(parts, sort_keys=True, default=repr).encode()
    ).hexdigest()


def _check_corners(problem: Problem) -> None:
    """Every point inside the bounds must give gains the law accepts. Each parameter's bounds
    lie in its own range (`bioimp.fit.bounds.FitParam`); the rules across fields, K_min <=
    K_max and K_min <= k_init <= K_max, are monotone in every parameter (values and positive
    factors), so they hold everywhere iff they hold at two corners: K_min's parameters at their
    upper bounds and K_max's at their lower ones, with k_init's at either end (the others at
    their lower bounds in the first, upper in the second)."""
    worst = {"k_min": 1, "k_max": 0}
    corners = np.array(
        [
            [(p.lo, p.hi)[worst.get(p.param.target, end)] for p in problem.fit_params]
            for end in (0, 1)
        ]
    )
    fields, by_name, joints = _effective_fields(problem, corners)
    param_list = [p.param for p in problem.fit_params]
    found = params.first_invalid(fields, param_list, by_name, joints)
    if found is not None:
        message = re.sub(
            r"configuration \d+ \(",
            "the corner (",
            found.replace("axes.", "parameters."),
        )
        raise BioimpError(
            f"{message}; narrow the bounds so that every point inside obeys it"
        )


def _scene(problem: Problem, dtype, xp=jnp):
    """``(model, reference, wrench, plants)``: what every simulation of the problem shares,
    the task's model and reference (`Problem.reference`), its wrench cut to the horizon (or
    None), and the robust loss's sampled plants in ``dtype`` (or None)."""
    task = problem.task
    wrench = problem.task_wrench
    if wrench is not None:
        wrench = wrench[: problem.n_steps]
    plants = None
    if problem.robust is not None:
        plants = jax.tree_util.tree_map(
            lambda a: xp.asarray(a, dtype), problem.robust.plants
        )
    return task.model(), problem.reference, wrench, plants


def _per_start_losses(problem: Problem, truncate_every=None):
    """``z (S, P) -> (losses (S,), (metrics, values))``: one batched `bioimp.simulate` call."""
    model, reference, wrench, plants = _scene(problem, _xla.mjx_dtype())
    joint_names = robots.joint_names(model)
    base = {**problem.task.gains, **problem.fixed}
    base_gains = adaptation.make(model.nu, **base, xp=np)
    param_list = [p.param for p in problem.fit_params]

    def gains_of(z):
        values = bounds.to_values(problem.fit_params, z)
        by_name = {p.name: values[:, i] for i, p in enumerate(problem.fit_params)}
        fields = params.gain_fields(
            base, base_gains, param_list, by_name, joint_names, xp=jnp
        )
        return adaptation.Gains(**fields), values

    robust = problem.robust
    # forward mode keeps no residuals: the steps' checkpoints would only add barriers
    checkpoints = {"checkpoint_every": None} if problem.gradient == "forward" else {}
    kernel = _kernel(problem)

    def losses(z):
        gains, values = gains_of(z)
        gains, plant = _with_plants(gains, plants, z.shape[0])
        m = sim.simulate(
            model,
            reference,
            gains,
            n_steps=problem.n_steps,
            backend=problem.backend,
            force=wrench,
            truncate_every=problem.truncate_every,
            plant=plant,
            kernel=kernel,
            **checkpoints,
        ).metrics
        per = loss.of(m, problem.weights, jnp)
        if robust is not None:
            per, m = _over_plants(per, m, robust, z.shape[0], jnp)
        return per, (m, values)

    return losses


def _kernel(problem: Problem) -> str:
    """The chain backend's loop for the fit's loss (`bioimp.sim.SimOptions.kernel`): on a GPU
    its Pallas kernels with the rule of the fit's gradient mode, ``"pallas"`` (reverse) or
    ``"pallas-jvp"`` (forward: the tangent kernel, one program a tangent and start),
    as ``"auto"`` leaves them out of every traced call (it cannot tell `jax.grad` from
    `jax.jvp`); else ``"auto"``."""
    if problem.backend == "chain" and jax.default_backend() == "gpu":
        return "pallas" if problem.gradient == "reverse" else "pallas-jvp"
    return "auto"


def _with_plants(gains, plants, n_starts: int, xp=jnp):
    """Every start's gains once per plant (start-major), and the plants once per start."""
    if plants is None:
        return gains, None
    n_plants = plants.batch_shape[0]
    gains = jax.tree_util.tree_map(lambda a: xp.repeat(a, n_plants, axis=0), gains)
    plant = jax.tree_util.tree_map(
        lambda a: xp.tile(a, (n_starts,) + (1,) * (a.ndim - 1)), plants
    )
    return gains, plant


def _over_plants(per, m, robust, n_starts: int, xp):
    """(S * M,) losses and metrics -> (S,): the losses by ``robust.aggregate``, the metrics as
    their mean over the plants."""
    shape = (n_starts, robust.n_plants)
    total = robust_mod.reduce(
        per.reshape(shape), robust.aggregate, robust.cvar_alpha, xp
    )
    mean = {
        k: xp.mean(xp.reshape(v, shape + v.shape[1:]).astype(per.dtype), axis=1)
        for k, v in m.items()
    }
    return total, mean


def _setup(problem: Problem):
    """``z -> ((sum, (losses, metrics, values)), grad (S, P))`` by ``problem.gradient``.

    Reverse mode differentiates the summed loss (each start's gradient is its own row, the
    starts being independent). Forward mode pushes one tangent per parameter, the same one-hot
    direction for every start, through the loop (`jax.jvp`, vmapped over the P tangents): no
    reverse pass and no checkpoints, at P times the forward work, which pays where a few starts
    leave a GPU idle (BENCHMARKS.md). Both give the same gradient to float rounding (tests).
    """
    losses = _per_start_losses(problem)

    if problem.gradient == "reverse":

        def summed(z):
            per_start, (m, values) = losses(z)
            return jnp.sum(per_start), (per_start, m, values)

        return jax.value_and_grad(summed, has_aux=True)

    def forward(z):
        n_starts, n_params = z.shape
        basis = jnp.broadcast_to(
            jnp.eye(n_params, dtype=z.dtype)[:, None, :], (n_params, n_starts, n_params)
        )
        push = lambda t: jax.jvp(losses, (z,), (t,), has_aux=True)
        per_start, d_loss, (m, values) = jax.vmap(push, out_axes=(None, 0, None))(basis)
        return (jnp.sum(per_start), (per_start, m, values)), d_loss.T

    return forward


def _check_init(problem: Problem, init, what: str = "init") -> None:
    """``init`` is (S, P) finite values, each inside its parameter's bounds (the fit's map into
    the bounds would otherwise move them there silently)."""
    names = problem.names
    try:
        values = np.asarray(init, float)
    except (TypeError, ValueError):
        raise BioimpError(f"{what}: must be an (S, P) array of numbers") from None
    if values.ndim != 2 or values.shape[1] != len(names) or values.shape[0] < 1:
        raise BioimpError(
            f"{what}: must have shape (starts, {len(names)}), one column per parameter "
            f"({', '.join(names)}); got {values.shape}"
        )
    for j, p in enumerate(problem.fit_params):
        column = values[:, j]
        bad = ~(np.isfinite(column) & (column >= p.lo) & (column <= p.hi))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise BioimpError(
                f"{what}: start {i} has {p.name} = {column[i]:g}, outside its bounds "
                f"[{p.lo:g}, {p.hi:g}]"
            )


def _effective_fields(problem: Problem, values: np.ndarray):
    """``(fields, values by name, joint names)``: the effective gain fields of (S, P) fitted
    values (`bioimp.params.gain_fields`, the rest as the problem fixes them), unchecked."""
    task = problem.task
    model = task.model()
    joints = robots.joint_names(model)
    base = {**task.gains, **problem.fixed}
    base_gains = adaptation.make(model.nu, **base, xp=np)
    by_name = {n: np.asarray(values[:, i], float) for i, n in enumerate(problem.names)}
    param_list = [p.param for p in problem.fit_params]
    fields = params.gain_fields(base, base_gains, param_list, by_name, joints)
    return fields, by_name, joints


def gains_for(problem: Problem, values: np.ndarray, xp=np, dtype=None):
    """`bioimp.adaptation.Gains` of (S, P) fitted values (the rest as the problem fixes them)."""
    fields, _, joints = _effective_fields(problem, values)
    if xp is np:
        return adaptation.make(len(joints), **fields, batch_shape=(len(values),), xp=np)
    return adaptation.make(
        len(joints),
        **fields,
        batch_shape=(len(values),),
        dtype=dtype or _xla.mjx_dtype(),
    )


def evaluate(problem: Problem, values: np.ndarray, backend: str) -> dict:
    """The metrics and loss of (S, P) values by the forward simulator: a JAX backend (the
    problem's is as fitted, in `bioimp._xla.mjx_dtype`) or ``"mujoco"`` (the C engine,
    float64). With sampled plants
    the metrics are their mean over the plants, ``loss`` the aggregate, and ``loss_per_plant``
    (S, M) each plant's."""
    _check_init(problem, values, "values")  # (S, P), finite, inside the bounds
    xp = np if backend == "mujoco" else jnp
    dtype = np.float64 if backend == "mujoco" else _xla.mjx_dtype()
    model, reference, wrench, plants = _scene(problem, dtype, xp)
    gains = gains_for(problem, values, xp=xp)
    robust = problem.robust
    gains, plant = _with_plants(gains, plants, len(values), xp)
    m = sim.simulate(
        model,
        reference,
        gains,
        n_steps=problem.n_steps,
        backend=backend,
        force=wrench,
        plant=plant,
    ).metrics
    m = {k: np.asarray(v) for k, v in m.items()}
    per = np.asarray(loss.of(m, problem.weights, np))
    if robust is None:
        m["loss"] = per
        return m
    total, m = _over_plants(per, m, robust, len(values), np)
    m["loss"] = total
    m["loss_per_plant"] = per.reshape(len(values), robust.n_plants)
    return m
