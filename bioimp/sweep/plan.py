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

from bioimp import adaptation, robots, sim, tasks
from bioimp.errors import BioimpError
from bioimp.sweep import design
from bioimp.sweep.spec import JOINT_GAINS, SCALAR_GAINS, SweepSpec, digests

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
    profile_axes: tuple[
        str, ...
    ]  # what scales each profile: "task.force_scale" / "task.payload_mass"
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
    size = min(size, n_configs)
    n_dev = jax.local_device_count() if backend == "mjx" else 1
    return (
        -(-size // n_dev) * n_dev
    )  # a multiple of the devices the chunk is sharded over


def make(
    spec: SweepSpec, backend: str | None = None, chunk_size: int | None = None
) -> Plan:
    backend = backend or spec.backend or sim.default_backend()
    task = tasks.get(spec.task)
    _check_inputs_unchanged(spec, task)
    if spec.duration is not None:
        task = _shortened(task, spec.duration)
    model = task.model()
    values = design.expand(spec)
    n_configs = len(next(iter(values.values())))
    n_steps = task.n_steps
    if "task.tau" in values:  # slower movements need a longer horizon (spec docstring)
        n_steps = round(n_steps * max(1.0, values["task.tau"].max() / task.dmp.tau))
    profiles, profile_axes = [], []
    if task.force is not None:
        profiles.append(_padded(task.force, n_steps))
        profile_axes.append("task.force_scale")
    if task.payload is not None or "task.payload_mass" in values:
        payload = task.payload or tasks.Payload(mass=1.0)
        t = np.arange(n_steps) * task.dt
        profiles.append(payload.weight(t, mass=1.0))
        profile_axes.append("task.payload_mass")
    if chunk_size is not None and (
        isinstance(chunk_size, bool) or int(chunk_size) != chunk_size or chunk_size < 1
    ):
        raise BioimpError(f"chunk_size: must be a positive integer, got {chunk_size!r}")
    chunk = chunk_size or spec.chunk_size or default_chunk_size(backend, n_configs)
    chunk = min(int(chunk), n_configs)  # a padded MJX chunk never outgrows the design
    if backend == "mjx":  # a multiple of the devices the chunk is sharded over
        import jax

        n_dev = jax.local_device_count()
        chunk = -(-chunk // n_dev) * n_dev
    n = len(robots.joint_names(model))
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
        profile_axes=tuple(profile_axes),
        spec_hash=spec.hash(backend),
    )
    check_values(plan)
    return plan


def _check_inputs_unchanged(spec: SweepSpec, task: tasks.Task) -> None:
    """The files the task was read from now are the ones the spec's identity was taken of."""
    now = digests(task)
    for role, recorded in spec.inputs.items():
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
        fields = gain_fields(plan, rows)
        problem = adaptation.find_invalid(fields)
        if problem is None:
            continue
        field, index, rule = problem
        config = int(rows[index[0]])
        joint = f" for joint {plan.joint_names[index[1]]}" if len(index) > 1 else ""
        related = {field, "k_min", "k_max"} if field in ("k_min", "k_init") else {field}
        axes = [a for a in plan.spec.axes if a.kind == "gain" and a.target in related]
        where = ", ".join(f"axes.{a.name}" for a in axes) or "fixed"
        values = ", ".join(f"{a.name} = {plan.values[a.name][config]:g}" for a in axes)
        raise BioimpError(
            f"{where}: configuration {config} ({values}) gives {field} = "
            f"{fields[field][index]:g}{joint}, but {field} must {rule}"
        )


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
    """The effective gain fields of configurations ``rows`` as numpy arrays (batch first),
    not yet validated: the task's gains, then [fixed], then the axes (factors last)."""
    c, n = len(rows), len(plan.joint_names)
    base = {**plan.task.gains, **plan.spec.fixed}
    shape = lambda name: (c, n) if name in JOINT_GAINS else (c,)
    fields = {}
    for name in SCALAR_GAINS + JOINT_GAINS:
        if name in base:
            value = np.asarray(base[name], float)
            fields[name] = np.broadcast_to(value, shape(name)).copy()
    gain_axes = [a for a in plan.spec.axes if a.kind == "gain"]
    # factors act last; k_init after K_min, whose (swept) value is k_init's default
    order = lambda a: (a.scale_base, a.target == "k_init")
    for axis in sorted(gain_axes, key=order):
        v = plan.values[axis.name][rows]
        if axis.target == "k_init" and "k_init" not in fields:
            fields["k_init"] = fields["k_min"].copy()
        elif (
            axis.target not in fields
        ):  # a default of `adaptation.make` (u_init = 0, ...)
            default = getattr(plan.base_gains, axis.target)
            fields[axis.target] = np.broadcast_to(default, shape(axis.target)).copy()
        if axis.scale_base:
            fields[axis.target] = fields[axis.target] * (
                v[:, None] if fields[axis.target].ndim == 2 else v
            )
        elif axis.joint is not None:
            fields[axis.target][:, plan.joint_names.index(axis.joint)] = v
        elif axis.target in JOINT_GAINS:
            fields[axis.target][:] = v[:, None]
        else:
            fields[axis.target] = v.copy()
    if "k_init" not in {a.target for a in gain_axes} and "k_init" not in base:
        fields["k_init"] = fields["k_min"].copy()  # K starts at K_min, also when swept
    if "gamma" not in fields:
        fields["gamma"] = fields["a"].copy()  # `adaptation.make`'s default: gamma = a
    if "mu" not in fields:
        fields["mu"] = np.full(c, adaptation.DEFAULT_MU)
    if "u_init" not in fields:
        fields["u_init"] = np.zeros((c, n))
    return fields


def chunk_inputs(plan: Plan, chunk: Chunk, pad: bool):
    """The batched inputs of ``chunk``: ``(ids, gains, goal, tau, weights)``.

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
    if plan.backend == "mjx":
        gains = adaptation.make(n, **fields, batch_shape=(c,), dtype=np.float32)
    else:
        gains = adaptation.make(n, **fields, batch_shape=(c,), xp=np)

    goal = tau = None
    if "task.tau" in plan.values:
        tau = plan.values["task.tau"][rows]
    offsets = [
        a for a in plan.spec.axes if a.kind == "condition" and a.target == "goal_offset"
    ]
    if offsets:
        goal = np.broadcast_to(np.asarray(plan.reference.goal, float), (c, n)).copy()
        for axis in offsets:
            v = plan.values[axis.name][rows]
            if axis.joint is None:
                goal += v[:, None]
            else:
                goal[:, plan.joint_names.index(axis.joint)] += v
    weights = None
    if plan.profiles is not None:
        weights = np.ones((c, len(plan.profile_axes)))
        for k, name in enumerate(plan.profile_axes):
            if name in plan.values:
                weights[:, k] = plan.values[name][rows]
            elif name == "task.payload_mass":
                weights[:, k] = plan.task.payload.mass
    return ids, gains, goal, tau, weights
