"""From a spec to chunks of work: the task, the design's values, and each chunk's batched inputs.

A `Plan` is everything a worker needs to evaluate any chunk (so a local run, a resumed run and a Ray
task all build the same plan from the same spec and get the same numbers). A `Chunk` is a
contiguous range of config ids evaluated as one batched `bioimp.simulate` call: the gains of its
configurations as one `Gains` pytree with a leading axis, and the task conditions as
per-configuration DMP goals / taus and force-profile weights. Rows are keyed by config id, so the
chunking of a run (which depends on the machine) never decides which configurations exist.

`make` checks every value of the design before anything runs: each configuration's effective
gains against `bioimp.adaptation`'s rules, naming the axes that produced a bad one.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from bioimp import adaptation, params, robots, sim, tasks
from bioimp._fields import digests
from bioimp._xla import mjx_precision
from bioimp.errors import BioimpError
from bioimp.sweep import design
from bioimp.sweep.spec import SweepSpec

# The throughput plateau starts at 32768 configurations on the H100 and H200 (BENCHMARKS.md).
MJX_GPU_CHUNK_MAX = 32768
# One configuration's forward working set: 2.5 kB measured on the H200 (XLA's memory analysis,
# 2000 steps), taken x3.
MJX_GPU_BYTES_PER_CONFIG = 8 * 1024
MJX_GPU_MEMORY_FRACTION = 0.5  # of the device's memory a chunk may plan for
MJX_CPU_CHUNK = 64
C_CHUNK_PER_CORE = 32
CHECK_BLOCK = 65536  # configurations validated at a time


@dataclasses.dataclass(frozen=True)
class Chunk:
    """Config ids ``start`` to ``stop - 1``, evaluated as one call and stored as one file."""

    start: int
    stop: int

    @property
    def ids(self) -> np.ndarray:
        return np.arange(self.start, self.stop)

    @property
    def size(self) -> int:
        return self.stop - self.start


def split(ids: np.ndarray, chunk_size: int) -> list[Chunk]:
    """Sorted config ids as chunks of at most ``chunk_size`` contiguous ids."""
    ids = np.asarray(ids, np.int64)
    if not len(ids):
        return []
    breaks = np.flatnonzero(np.diff(ids) != 1) + 1
    chunks = []
    for run in np.split(ids, breaks):
        for lo in range(0, len(run), chunk_size):
            part = run[lo : lo + chunk_size]
            chunks.append(Chunk(int(part[0]), int(part[-1]) + 1))
    return chunks


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    spec: SweepSpec
    task: tasks.Task
    model: object
    joint_names: tuple[str, ...]
    reference: object  # DMPParams or (n,) posture
    base_gains: (
        adaptation.Gains
    )  # the task's gains with [fixed] applied, numpy, no batch
    backend: str
    n_steps: int
    chunk_size: int
    n_configs: int
    values: dict  # axis name -> (n_configs,) values
    profiles: np.ndarray | None  # (K, n_steps, 6) force profiles
    # what weights each profile ("task.force_scale" / "task.payload_mass") and its weight when
    # that condition is not swept (1, the task's payload mass)
    profile_axes: tuple[str, ...]
    profile_weights: tuple[float, ...]
    spec_hash: str

    def chunks(self, ids: np.ndarray | None = None) -> list[Chunk]:
        """The chunks of ``ids`` (default: every configuration)."""
        return split(np.arange(self.n_configs) if ids is None else ids, self.chunk_size)


def default_chunk_size(backend: str, n_configs: int) -> int:
    import jax

    if backend == "mujoco":
        size = C_CHUNK_PER_CORE * max(1, os.cpu_count() or 1)
    elif jax.default_backend() == "cpu":
        size = MJX_CPU_CHUNK
    else:  # sized to the device's memory, a power of two, at most the best measured batch
        stats = jax.local_devices()[0].memory_stats() or {}
        budget = stats.get("bytes_limit", 16 * 2**30) * MJX_GPU_MEMORY_FRACTION
        fit = max(256, int(budget // MJX_GPU_BYTES_PER_CONFIG))
        size = (
            min(MJX_GPU_CHUNK_MAX, 2 ** (fit.bit_length() - 1))
            * jax.local_device_count()
        )
    return min(size, n_configs)


def make(
    spec: SweepSpec, backend: str | None = None, chunk_size: int | None = None
) -> Plan:
    # checked here, before a directory is accepted or cleared for it
    backend = backend or spec.backend
    if backend is not None:
        sim.check_backend(backend)
    task = spec.loaded_task
    if task is None:  # a spec built without loading its task: read it now
        task = tasks.get(spec.task)
    _check_inputs_unchanged(spec, task, reread=spec.loaded_task is None)
    if spec.duration is not None:
        task = _shortened(task, spec.duration)
    model = task.model()
    # the default for this model (the chain backend where it runs it), or the named one
    # checked against the model
    backend = sim.check_backend(backend or sim.default_backend(model), model)
    values = design.expand(spec)
    n_configs = len(next(iter(values.values())))
    n_steps = task.n_steps
    if "task.tau" in values:  # slower movements need a longer horizon (spec docstring)
        n_steps = round(n_steps * max(1.0, values["task.tau"].max() / task.dmp.tau))
    profiles, conditions, weights = task.wrench_profiles(
        n_steps, payload="task.payload_mass" in values
    )
    if chunk_size is not None and (
        isinstance(chunk_size, bool) or int(chunk_size) != chunk_size or chunk_size < 1
    ):
        raise BioimpError(f"chunk_size: must be a positive integer, got {chunk_size!r}")
    chunk = chunk_size or spec.chunk_size or default_chunk_size(backend, n_configs)
    chunk = min(int(chunk), n_configs)  # a padded JAX chunk never outgrows the design
    if (
        backend in sim.JAX_BACKENDS
    ):  # a multiple of the devices the chunk is sharded over
        from bioimp.sim import _devices

        chunk = _devices.padded(chunk)
    n = len(robots.joint_names(model))
    base_gains = spec.base_gains
    if base_gains is None or spec.loaded_task is None:
        base_gains = adaptation.make(n, **{**task.gains, **spec.fixed}, xp=np)
    plan = Plan(
        spec=spec,
        task=task,
        model=model,
        joint_names=robots.joint_names(model),
        reference=task.reference(),
        base_gains=base_gains,
        backend=backend,
        n_steps=n_steps,
        chunk_size=int(chunk),
        n_configs=n_configs,
        values=values,
        profiles=np.stack(profiles) if profiles else None,
        profile_axes=tuple(f"task.{c}" for c in conditions),
        profile_weights=tuple(weights),
        spec_hash=spec.hash(backend),
    )
    check_values(plan)
    return plan


def _check_inputs_unchanged(spec: SweepSpec, task: tasks.Task, reread: bool) -> None:
    """The files read now are the ones the spec's identity was taken of: the robot (which every
    plan compiles), and with ``reread`` the task's own files too."""
    now = digests(task)
    for role, recorded in spec.inputs.items():
        if not reread and role not in ("robot", "robot model"):
            continue
        if now.get(role, {}).get("sha256") != recorded["sha256"]:
            raise BioimpError(
                f"task: the {role} file {recorded['path']} changed after the spec was read; "
                "load the spec again"
            )


def check_values(plan: Plan) -> None:
    """Every configuration's effective gains obey `bioimp.adaptation`'s rules, else name the axes.

    Raises:
      BioimpError: ``axes.<name>: ...`` with the first bad configuration's id and values.
    """
    for lo in range(0, plan.n_configs, CHECK_BLOCK):
        rows = np.arange(lo, min(lo + CHECK_BLOCK, plan.n_configs))
        message = params.first_invalid(
            gain_fields(plan, rows),
            [a.param for a in plan.spec.axes],
            {name: v[rows] for name, v in plan.values.items()},
            plan.joint_names,
            offset=lo,
        )
        if message is not None:
            raise BioimpError(message)


def _shortened(task: tasks.Task, duration: float) -> tasks.Task:
    n = round(duration * task.control_rate)
    force = None
    if task.force is not None:
        force = _padded(task.force, n)
    return dataclasses.replace(task, duration=duration, force=force)


def _padded(force: np.ndarray, n: int) -> np.ndarray:
    """The first n rows of a (T, 6) profile, zero beyond its end."""
    out = np.zeros((n, 6))
    m = min(n, len(force))
    out[:m] = force[:m]
    return out


def gain_fields(plan: Plan, rows: np.ndarray) -> dict:
    """The effective gain fields of configurations ``rows`` (`bioimp.params.gain_fields`)."""
    return params.gain_fields(
        {**plan.task.gains, **plan.spec.fixed},
        plan.base_gains,
        [a.param for a in plan.spec.axes],
        {name: v[rows] for name, v in plan.values.items()},
        plan.joint_names,
    )


def condition_inputs(plan: Plan, values: dict, xp=np):
    """``(goal (c, n) or None, tau (c,) or None, force weights (c, K) or None)`` of
    configurations whose axis values are ``values`` (name -> (c,)); ``xp`` ``numpy`` (sweeps) or
    ``jax.numpy`` (differentiable in ``values``, `bioimp.sensitivity.dgsm`)."""
    c = len(next(iter(values.values())))
    n = len(plan.joint_names)
    dtype = float if xp is np else next(iter(values.values())).dtype
    goal = tau = weights = None
    if "task.tau" in values:
        tau = values["task.tau"]
    offsets = [
        a for a in plan.spec.axes if a.kind == "condition" and a.target == "goal_offset"
    ]
    if offsets:
        goal = xp.broadcast_to(xp.asarray(plan.reference.goal, dtype), (c, n))
        for axis in offsets:
            v = xp.asarray(values[axis.name], dtype)[:, None]
            if axis.joint is None:
                goal = goal + v
            else:
                one = np.asarray(plan.joint_names) == axis.joint
                goal = goal + xp.where(one, v, xp.zeros((), dtype))
    if plan.profiles is not None:
        weights = xp.tile(xp.asarray(plan.profile_weights, dtype), (c, 1))
        for k, name in enumerate(plan.profile_axes):
            if name in values:
                column = np.arange(len(plan.profile_axes)) == k
                weights = xp.where(
                    column, xp.asarray(values[name], dtype)[:, None], weights
                )
    return goal, tau, weights


def chunk_inputs(plan: Plan, chunk: Chunk, pad: bool):
    """The batched inputs of ``chunk``: ``(ids, gains, goal, tau, weights, plant)``; ``plant``
    is None unless the spec varies the simulated arm (``model.*`` axes: `bioimp.sim.PlantParams`).

    With ``pad`` the chunk is filled up to ``chunk_size`` by repeating its last configuration,
    so every chunk has the same shape and the compiled program is reused; ``ids`` lists only the
    real configurations (the first ``len(ids)`` rows).
    """
    ids = chunk.ids
    rows = ids
    if pad and len(ids) < plan.chunk_size:
        rows = np.concatenate([ids, np.full(plan.chunk_size - len(ids), ids[-1])])
    c, n = len(rows), len(plan.joint_names)
    fields = gain_fields(plan, rows)
    # the JAX backends run in JAX's default float (float32, or float64 under JAX_ENABLE_X64),
    # C in float64
    if plan.backend in sim.JAX_BACKENDS:
        dtype = np.float64 if mjx_precision() else np.float32
        gains = adaptation.make(n, **fields, batch_shape=(c,), dtype=dtype)
    else:
        dtype = np.float64
        gains = adaptation.make(n, **fields, batch_shape=(c,), xp=np)

    goal, tau, weights = condition_inputs(
        plan, {name: v[rows] for name, v in plan.values.items()}
    )
    plant = None
    kwargs = params.plant_inputs(
        [a.param for a in plan.spec.axes],
        {name: v[rows] for name, v in plan.values.items()},
        plan.model,
    )
    if kwargs:
        plant = sim.plant_params(plan.model, (c,), **kwargs, dtype=dtype)
    return ids, gains, goal, tau, weights, plant
