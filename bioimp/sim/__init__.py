"""The closed loop (paper Sec. 3.2-3.3, Fig. 2): reference -> adaptation law -> torque -> physics.

Per control step: the reference x_r, x_r_dot (a DMP rolled out inside the loop, or an explicit
trajectory), the errors e, e_dot (Eqs. 10-11), the law's new K and u and the torque tau_c = u + v
(Eqs. 8-9, 14, 18, 22, 25, 26), the total torque = dynamics compensation + tau_c clipped to the
motors' limits, an optional external wrench at the end effector (the J^T F of Eq. 7), and one
physics step at the model's timestep. Metrics accumulate in the loop (`bioimp.metrics`).

Three backends sit behind `simulate`:

- ``"chain"``: the serial-chain dynamics written directly in JAX (`bioimp.sim._chain`), for
  models that are a chain of hinge joints without contacts (the built-in arms and users' MJCF
  of that shape); the default on an accelerator wherever it applies.
- ``"mjx"``: MuJoCo MJX, for any model MJX runs (joint-limit constraints included).
- ``"mujoco"``: the MuJoCo C engine through `mujoco.batch`, multi-threaded, float64; the default
  when JAX sees no accelerator, and the oracle for the JAX backends.

The two JAX backends share one closed loop (`bioimp.sim._loop`): the whole run one `lax.scan`,
vmapped over the gains, compiled once per (backend, model, options, batch shape) and
differentiable (``jax.grad`` and ``jax.jvp`` through `simulate` work). Each is one module that
prepares a model (``Plant``) and supplies its physics step; one registry maps their names
(`JAX_BACKENDS`) to those modules.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import weakref
from typing import Literal

import jax
import mujoco
import numpy as np

from bioimp import _checks, _xla, adaptation, dmp, robots
from bioimp.errors import BioimpError
from bioimp.sim import (
    _chain_kernel,
    _plant,
    _programs,
    chain_backend,
    mujoco_backend,
)
from bioimp.sim._control import TRACE_FIELDS
from bioimp.sim._inputs import (
    check_dmp_reference,
    check_force_weights,
    explicit_reference,
    external_force,
    traced,
    under_jit,
)
from bioimp.sim._model import physics_model
from bioimp.sim._options import (
    COMPENSATIONS,
    DEFAULT_CHECKPOINT_EVERY,
    DEFAULT_MAX_QVEL,
    JOINT_LIMITS,
    SimOptions,
)
from bioimp.sim._plant import FRICTION_VELOCITY, PlantParams, plant_params

# the JAX backends: name -> the module with ``Plant(model, joint_limits)`` and ``batched``,
# imported where first used (`_backend_module`): importing MJX takes seconds, and a run on the
# chain backend never touches it
_JAX_MODULES = {"chain": chain_backend.__name__, "mjx": "bioimp.sim.mjx_backend"}
JAX_BACKENDS = tuple(_JAX_MODULES)
BACKENDS = (*JAX_BACKENDS, "mujoco")
__all__ = [
    "BACKENDS",
    "JAX_BACKENDS",
    "COMPENSATIONS",
    "FRICTION_VELOCITY",
    "JOINT_LIMITS",
    "PlantParams",
    "TRACE_FIELDS",
    "SimOptions",
    "SimResult",
    "check_backend",
    "default_backend",
    "device_name",
    "is_chain",
    "jax_backend",
    "physics_model",
    "plant_params",
    "simulate",
]


@dataclasses.dataclass(frozen=True)
class SimResult:
    """What a run returns.

    Attributes:
      metrics: name -> array of shape ``batch`` (or ``batch + (n_joints,)`` for per-joint ones); see
        `bioimp.metrics`. JAX arrays from the JAX backends (so they can be differentiated),
        numpy from the C backend.
      traces: None, or name -> ``batch + (n_steps / trace_every, n_joints)`` arrays (`TRACE_FIELDS`)
        sampled at t = i * trace_every * dt: the compliant profile Omega of Eq. 15.
      backend: the backend that ran (one of `BACKENDS`).
      device: where it ran, e.g. ``"cpu:cpu"`` or ``"gpu:NVIDIA H100 80GB HBM3"``.
      dt: the control period, s.
    """

    metrics: dict
    traces: dict | None
    backend: str
    device: str
    dt: float


def device_name() -> str:
    """Where the JAX backends run, e.g. ``"gpu:NVIDIA H100 80GB HBM3"`` or ``"cpu:cpu"``."""
    dev = jax.devices()[0]
    return f"{dev.platform}:{getattr(dev, 'device_kind', dev.platform)}"


def _backend_module(backend: str):
    """The module of JAX backend ``backend`` (a name in `JAX_BACKENDS`), imported now if it is
    not yet."""
    return importlib.import_module(_JAX_MODULES[backend])


def __getattr__(name: str):
    if name == "mjx_backend":  # ``bioimp.sim.mjx_backend`` before anything imported it
        return _backend_module("mjx")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def check_backend(backend, model=None) -> str:
    """``backend`` if it is one of `BACKENDS` (and, given ``model``, runs it: the chain backend
    only runs serial chains, `is_chain`), else a named error."""
    _checks.choice(backend, BACKENDS, "backend")
    if backend == "chain" and model is not None and not is_chain(model):
        try:
            chain_backend.check_model(model)
        except BioimpError as err:
            raise BioimpError(
                f'backend: "chain" does not run this model ({err}); use backend="mjx"'
            ) from None
    return backend


_CHAINS: dict = {}  # model content -> whether the chain backend runs it


def is_chain(model) -> bool:
    """Whether the ``"chain"`` backend runs ``model``: a serial chain of hinge joints without
    contacts (`bioimp.sim._chain.from_model` accepts it)."""
    content = robots.content_sha256(model)
    if content not in _CHAINS:
        try:
            chain_backend.check_model(model)
            _CHAINS[content] = True
        except BioimpError:
            _CHAINS[content] = False
    return _CHAINS[content]


def jax_backend(model=None) -> str:
    """The JAX (differentiable) backend fits, DGSM and local elasticities run on for
    ``model``: on an accelerator ``"chain"`` where it runs the model (`is_chain`; without a
    model, the one for a chain, the built-in arms), else ``"mjx"``; on a CPU ``"mjx"``. XLA:CPU
    compiles the chain's unrolled step's forward-mode derivatives about 2x slower than MJX's
    (DGSM and local elasticities of the pouring task: 77-100 s against 38-49 s on the 2-core
    machine; reverse mode about the same), which is most of a CPU-sized study's or fit's wall
    time; ``backend="chain"`` by name still runs it there, at 6.7x MJX's gradient rate once
    compiled (BENCHMARKS.md)."""
    if jax.default_backend() == "cpu":
        return "mjx"
    return "chain" if model is None or is_chain(model) else "mjx"


def default_backend(model=None) -> str:
    """The backend `simulate` runs when none is named: on an accelerator the JAX backend for the
    model (`jax_backend`: ``"chain"`` for a chain, else ``"mjx"``); on a CPU the C engine
    (``"mujoco"``): float64, its loop compiled once and cached, where the chain backend's 10 s
    compile costs more than it saves on a short run (it runs 1.6x faster once compiled on the
    2-core machine; BENCHMARKS.md)."""
    if jax.default_backend() != "cpu":
        return jax_backend(model)
    return "mujoco"


_PLANTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


@functools.partial(jax.jit, static_argnums=(1, 3))
def _dmp_rollout_batched(params, n_steps, dt, scheme):
    """(B, T, n) references for a DMP whose goal (B, n) and tau (B,) vary per configuration."""
    roll = lambda p: dmp.rollout(p, n_steps, dt, scheme=scheme)
    return jax.vmap(roll, in_axes=(_dmp_batch_axes(),))(params)


def _plant_and_cache(model, joint_limits, backend="mjx"):
    """A JAX backend's prepared plant of a model, its caches of compiled runs and of programs
    read back from disk (`_programs`), and the key they are cached under (backend, joint limits,
    precision, content), built once per model object, content, backend and JAX precision: a
    model edited in place (its gravity, a mass, the time step) is prepared again, and one
    prepared in float32 is not one of float64."""
    content = robots.content_sha256(model)
    plants = _PLANTS.setdefault(model, {})
    key = (backend, joint_limits, _xla.mjx_precision(), content)
    if key not in plants:
        # the plants of the model's earlier content go
        for old in [k for k in plants if k[3] != content]:
            del plants[old]
        # concrete device arrays even when the first call is traced (simulate inside jax.jit or
        # jax.grad): the plant is cached, and a cached tracer would leak into later traces
        with jax.ensure_compile_time_eval():
            plant = _backend_module(backend).Plant(model, joint_limits)
            plants[key] = (plant, {}, {}, key)
    return plants[key]


def _check_gains(gains, n_joints):
    if not isinstance(gains, adaptation.Gains):
        raise BioimpError(
            "gains: must be a bioimp.adaptation.Gains (see adaptation.make)"
        )
    if gains.n_joints != n_joints:
        raise BioimpError(
            f"gains: built for {gains.n_joints} joints but the model has {n_joints}"
        )
    batch = gains.batch_shape  # a Gains built by hand: every field of one batch shape
    for name in adaptation.SCALAR_FIELDS + adaptation.JOINT_FIELDS:
        want = batch + ((n_joints,) if name in adaptation.JOINT_FIELDS else ())
        got = tuple(np.shape(getattr(gains, name)))
        if got != want:
            raise BioimpError(
                f"gains.{name}: has shape {got}, but the gains' batch shape (that of pi) "
                f"makes it {want}; adaptation.make builds consistent gains"
            )
    # values too: gains edited with dataclasses.replace skip adaptation.make's checks
    adaptation.check_values(gains)


def simulate(
    model: mujoco.MjModel,
    reference,
    gains: adaptation.Gains,
    *,
    n_steps: int | None = None,
    backend: Literal["chain", "mjx", "mujoco"] | None = None,
    compensation: str = "bias",
    law: str = "biomimetic",
    force=None,
    force_weights=None,
    goal=None,
    tau=None,
    trace_every: int | None = None,
    max_qvel: float = DEFAULT_MAX_QVEL,
    dmp_scheme: str = "euler",
    joint_limits: str = "off",
    checkpoint_every: int | tuple[int, ...] | None = DEFAULT_CHECKPOINT_EVERY,
    unroll: int = 1,
    static_indexing: str = "auto",
    damping_solve: str = "unrolled",
    truncate_every: int | None = None,
    kernel: str = "auto",
    plant: PlantParams | None = None,
    nthread: int = 0,
) -> SimResult:
    """Run the closed loop for one configuration or a batch of them.

    Args:
      model: the robot (`bioimp.robots.load`); its timestep is the control period.
      reference: a fitted `bioimp.dmp.DMPParams`, a (T, n) angle trajectory (rad), a pair
        (angles, velocities), or a (n,) fixed posture with zero velocity.
      gains: `bioimp.adaptation.Gains`; leading batch axes run as one compiled, vmapped call.
      n_steps: control steps; default: the explicit reference's length (required for DMPs and
        postures).
      backend: ``"chain"``, ``"mjx"`` or ``"mujoco"``; default `default_backend` of the model.
      compensation: ``"bias"`` (default), ``"gravity"`` or ``"none"``.
      law: ``"biomimetic"`` (default, Eqs. 22, 25, 26) or ``"original"`` (Eqs. 22-23).
      force: optional (n_steps, 3) force or (n_steps, 6) wrench (N, N m), world frame, at the
        end-effector site; or a stack (K, n_steps, 3|6) of profiles mixed by ``force_weights``.
      force_weights: optional (K,) or (batch..., K) weights: configuration b feels
        sum_k w[b, k] F_k(t) (e.g. a force amplitude and a payload mass per configuration).
      goal: DMP references only: a new goal, (n,) or (batch..., n) per configuration.
      tau: DMP references only: a new temporal constant, () or (batch...) per configuration.
      trace_every: record traces every this many steps (a divisor of n_steps); None for none.
      max_qvel: |q_dot| (rad/s) beyond which a run is flagged ``diverged``.
      dmp_scheme: the DMP reference's integration scheme.
      joint_limits: ``"off"`` (default; differentiable, the ``out_of_range`` metric flags runs that
        leave the joints' range) or ``"on"`` (MuJoCo's joint-limit constraints, MJX and C
        backends only; see `SimOptions`).
      checkpoint_every: JAX backends: steps per `jax.checkpoint`ed block, bounding the memory of
        `jax.grad` through the run (see `SimOptions`); no effect on the values.
      unroll: JAX backends: loop steps per compiled iteration (`jax.lax.scan` unroll).
      static_indexing: MJX: ``"auto"``, ``"slices"`` or ``"gathers"`` (see `SimOptions`); no
        effect on the other backends.
      damping_solve: MJX: ``"unrolled"`` or ``"mjx"`` (see `SimOptions`); no effect on the
        other backends.
      truncate_every: JAX backends: truncated backpropagation, the loop state's gradient cut every this
        many steps (see `SimOptions`); no effect on the values.
      kernel: chain backend: ``"auto"`` (default), ``"xla"``, ``"pallas"`` or ``"pallas-jvp"``, how its forward
        loop runs (see `SimOptions`); the values agree to float rounding.
      plant: None (the simulated arm is ``model``, which the controller compensates exactly), or
        the simulated arm's parameters, `PlantParams` with the gains' batch shape
        (`plant_params` builds them): the physics runs with them while the compensation stays
        ``model``'s at the measured state (`bioimp.sim._plant`).
      nthread: C backend threads (0: all CPUs).

    Returns:
      A `SimResult`.

    Raises:
      BioimpError: a reference, gains or force that do not fit the model, or a bad option.
    """
    if backend is None:
        backend = default_backend(model)
        if backend == "chain" and joint_limits == "on":
            backend = "mjx"  # the joint-limit constraints are MJX's (and C's)
    backend = check_backend(backend)
    if backend == "mujoco":
        given = dict(
            reference=reference,
            gains=gains,
            force=force,
            force_weights=force_weights,
            goal=goal,
            tau=tau,
            plant=plant,
        )
        names = [k for k, v in given.items() if traced(v)]
        if names:
            raise BioimpError(
                f"backend: JAX traces this call's {', '.join(names)} (jax.grad, jax.jit or "
                'jax.vmap), and the C backend ("mujoco") runs outside JAX; use '
                + " or ".join(
                    f'backend="{b}"'
                    for b in JAX_BACKENDS
                    if b != "chain" or is_chain(model)
                )
            )
    n = model.nu
    _check_gains(gains, n)
    dt = float(model.opt.timestep)
    if n_steps is not None:  # checked before a reference of that length is built
        if not (_checks.is_integer(n_steps) and n_steps >= 1):
            raise BioimpError(f"n_steps: must be a positive integer, got {n_steps!r}")
        _checks.check_steps(int(n_steps), "n_steps:")
    if not (_checks.is_integer(nthread) and nthread >= 0):
        raise BioimpError(
            f"nthread: must be an integer >= 0 (0: all CPUs), got {nthread!r}"
        )
    if isinstance(reference, dmp.DMPParams):
        check_dmp_reference(reference, n)
        if n_steps is None:
            raise BioimpError("n_steps: required with a DMP reference")
        ref = reference
    else:
        ref = explicit_reference(reference, n, n_steps, dt)
        n_steps = len(ref[0])
    opts = SimOptions(
        n_steps=int(n_steps),
        compensation=compensation,
        law=law,
        trace_every=trace_every,
        max_qvel=float(max_qvel),
        dmp_scheme=dmp_scheme,
        joint_limits=joint_limits,
        checkpoint_every=checkpoint_every,
        unroll=unroll,
        static_indexing=static_indexing,
        damping_solve=damping_solve,
        truncate_every=truncate_every,
        kernel=kernel,
    )
    if opts.kernel in ("pallas", "pallas-jvp") and backend != "chain":
        raise BioimpError(
            f'kernel: "{opts.kernel}" runs the chain backend\'s loop, not backend "{backend}"; give '
            'kernel="auto" (or backend="chain")'
        )
    wrench = external_force(force, opts.n_steps)
    batch_shape = gains.batch_shape
    weights = check_force_weights(
        force_weights, None if wrench is None else wrench.shape[1], batch_shape
    )
    ref, ref_batched = _with_conditions(ref, goal, tau, batch_shape, n)
    if plant is not None:
        _plant.check(plant, model, batch_shape)
    if backend in _JAX_MODULES:
        return _simulate_jax(
            backend, model, opts, gains, ref, ref_batched, wrench, weights, dt, plant
        )
    return _simulate_mujoco(
        model, opts, gains, ref, ref_batched, wrench, weights, dt, nthread, plant
    )


def _with_conditions(ref, goal, tau, batch_shape, n):
    """The reference with the goal / tau conditions in; and whether they carry the batch axes."""
    if goal is None and tau is None:
        return ref, False
    if not isinstance(ref, dmp.DMPParams):
        raise BioimpError("goal, tau: apply to a DMP reference only")
    dtype = ref.x0.dtype
    g = ref.goal if goal is None else jax.numpy.asarray(goal, dtype)
    t = ref.tau if tau is None else jax.numpy.asarray(tau, dtype)
    if g.shape not in ((n,), tuple(batch_shape) + (n,)):
        raise BioimpError(
            f"goal: expected {_shapes((n,), tuple(batch_shape) + (n,))}, got {g.shape}"
        )
    if t.shape not in ((), tuple(batch_shape)):
        raise BioimpError(
            f"tau: expected {_shapes((), tuple(batch_shape))}, got {t.shape}"
        )
    if not (traced(g) or traced(t)) and not (
        np.all(np.isfinite(np.asarray(g))) and np.all(np.asarray(t) > 0)
    ):
        raise BioimpError(
            "goal, tau: must be finite, with tau > 0"
        )  # values, not tracers
    batched = g.ndim > 1 or t.ndim > 0
    if batched:  # both carry the batch axes, so one vmap signature serves every case
        g = jax.numpy.broadcast_to(g, tuple(batch_shape) + (n,))
        t = jax.numpy.broadcast_to(t, tuple(batch_shape))
    return dataclasses.replace(ref, goal=g, tau=t), batched


def _shapes(*allowed) -> str:
    """``(7,) or (4, 7)``, each allowed shape once."""
    return " or ".join(str(s) for s in dict.fromkeys(allowed))


def _dmp_batch_axes():
    """vmap axes of a DMP whose goal and tau carry the batch axis; the fit itself is shared."""
    axes = {f.name: None for f in dataclasses.fields(dmp.DMPParams)}
    return dmp.DMPParams(**{**axes, "goal": 0, "tau": 0})


def _simulate_jax(
    backend, model, opts, gains, ref, ref_batched, wrench, weights, dt, plant
):
    prepared, compiled, programs, plant_key = _plant_and_cache(
        model, opts.joint_limits, backend
    )
    batch_ndim = len(gains.batch_shape)
    per_config_mix = weights is not None and weights.ndim > 1
    key = (
        opts,
        batch_ndim,
        isinstance(ref, dmp.DMPParams),
        ref_batched,
        None if wrench is None else wrench.shape[1],
        weights is None,
        per_config_mix,
        plant is None,
    )
    if key not in compiled:
        compiled[key] = jax.jit(
            _backend_module(backend).batched(
                prepared,
                opts,
                batch_ndim,
                _dmp_batch_axes() if ref_batched else None,
                0 if per_config_mix else None,
                None if plant is None else 0,
            )
        )
    dtype = gains.alpha.dtype
    if not isinstance(ref, dmp.DMPParams):
        ref = tuple(jax.numpy.asarray(a, dtype) for a in ref)
    force = None if wrench is None else jax.numpy.asarray(wrench, dtype)
    weights = None if weights is None else jax.numpy.asarray(weights, dtype)
    if plant is not None:
        plant = jax.tree_util.tree_map(lambda a: jax.numpy.asarray(a, dtype), plant)
    args = (gains, ref, force, weights, plant)
    kernel = backend == "chain" and _runs_kernel(opts, ref_batched, args)
    if kernel:  # one Pallas kernel for the whole run
        key = ("pallas", *key)
        if key not in compiled:
            compiled[key] = jax.jit(
                _chain_kernel.batched(
                    prepared,
                    opts,
                    batch_ndim,
                    per_config_mix,
                    plant is not None,
                    interpret=jax.default_backend() != "gpu",
                )
            )
    # kept on disk where a compilation cache is set: a later process reads it, untraced
    if _programs.usable(args):
        metrics, traces = _programs.call(
            compiled[key], (plant_key, key), args, programs
        )
    elif kernel:
        try:
            if under_jit(args):
                # traced into the caller's program: through this call's own jit, JAX would
                # trace the kernels' primal (the forward kernel) before their derivative rule
                # under jax.jvp, and drop it (a third of a fit's trace)
                args = jax.tree_util.tree_map(jax.numpy.asarray, args)
                metrics, traces = compiled[key].__wrapped__(*args)
            else:
                metrics, traces = compiled[key](*args)
        except TypeError as err:  # jax.jvp: the kernels have a reverse-mode rule only
            if "custom_vjp" not in str(err):
                raise
            raise BioimpError(
                'kernel: "pallas" differentiates in reverse mode only (jax.grad, jax.vjp); '
                'under jax.jvp give kernel="pallas-jvp", "xla" or "auto"'
            ) from None
    else:
        metrics, traces = compiled[key](*args)
    return SimResult(metrics, traces, backend, device_name(), dt)


def _runs_kernel(opts, ref_batched, args) -> bool:
    """Whether the chain backend runs this call in its Pallas kernels (`SimOptions.kernel`);
    a ``"pallas"`` they cannot run is a named error."""
    if opts.kernel == "xla":
        return False
    why = _chain_kernel.unsupported(opts, ref_batched)
    if opts.kernel in ("pallas", "pallas-jvp"):
        if why is not None:
            raise BioimpError(
                f'kernel: "{opts.kernel}" does not run {why}; give kernel="auto" or "xla"'
            )
        return (
            True  # under jax.jit and jax.grad (jax.jvp) too; the other mode is an error
        )
    # "auto" cannot tell jax.grad from jax.jvp by its tracers: only untraced calls
    untraced = not any(traced(a) for a in args)
    return why is None and untraced and jax.default_backend() == "gpu"


def _dmp_reference_f64(ref, ref_batched, opts, dt):
    """The DMP rolled out in float64 (whatever JAX's default), as the C backend's arithmetic is:
    (T, n) shared, or time-major (T, B, n) when goal / tau vary per configuration."""
    if not ref_batched:
        return dmp.rollout_f64(ref, opts.n_steps, dt, scheme=opts.dmp_scheme)
    with jax.enable_x64(True):
        ref = jax.tree_util.tree_map(
            lambda a: jax.numpy.asarray(np.asarray(a, np.float64)), ref
        )
        flat = lambda a, tail: a.reshape((-1,) + a.shape[a.ndim - tail :])
        ref = dataclasses.replace(ref, goal=flat(ref.goal, 1), tau=flat(ref.tau, 0))
        x_r, x_r_dot = _dmp_rollout_batched(ref, opts.n_steps, dt, opts.dmp_scheme)
        return tuple(np.asarray(a).transpose(1, 0, 2) for a in (x_r, x_r_dot))


def _simulate_mujoco(
    model, opts, gains, ref, ref_batched, wrench, weights, dt, nthread, plant
):
    batch_shape = gains.batch_shape
    if isinstance(ref, dmp.DMPParams):
        ref = _dmp_reference_f64(ref, ref_batched, opts, dt)
    flat = jax.tree_util.tree_map(
        lambda a: np.asarray(a).reshape((-1,) + np.shape(a)[len(batch_shape) :]), gains
    )
    if weights is not None and weights.ndim > 1:
        weights = weights.reshape(-1, weights.shape[-1])
    if plant is not None:
        plant = jax.tree_util.tree_map(
            lambda a: np.asarray(a, np.float64).reshape(
                (-1,) + np.shape(a)[len(batch_shape) :]
            ),
            plant,
        )
    metrics, traces = mujoco_backend.rollout(
        model, opts, flat, ref[0], ref[1], wrench, weights, nthread=nthread, plant=plant
    )
    unflat = lambda a: a.reshape(batch_shape + a.shape[1:])
    metrics = {k: unflat(v) for k, v in metrics.items()}
    traces = None if traces is None else {k: unflat(v) for k, v in traces.items()}
    return SimResult(metrics, traces, "mujoco", "cpu:mujoco-c", dt)
