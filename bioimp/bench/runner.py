"""The benchmark's two entry points: `run`, the quick table (one forward row per backend), and
`suite`, the full benchmark in one process on one machine, part by part.

The suite's parts (`bioimp.bench.sizes.SUITE_PARTS`) are `PARTS`, a registry from each name to
the function that yields its rows (`bioimp.bench.row.Row`) from one `Plan`, the sizes and
settings every part reads. Parts run in the registry's order whatever order they are asked
for. What each kind of row measures is its own module: `throughput` (the JAX backends and
`bioimp.simulate`), `host` (the CPU ceilings), `parity`, `compile_cache`, `profiles` and
`fitting`; `timing` is how a compiled program is timed.
"""

from __future__ import annotations

import atexit
import dataclasses
import inspect
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence

import bioimp
from bioimp import provenance, sim
from bioimp.bench import fitting, host, parity, throughput
from bioimp.bench._workload import reference
from bioimp.bench.compile_cache import compile_cache_rows
from bioimp.bench.profiles import profile_rows
from bioimp.bench.row import Row
from bioimp.bench.sizes import (
    BENCH_BACKENDS,
    C_BATCH,
    COMPILE_BATCH,
    DEFAULT_BATCH,
    DEFAULT_PARTS,
    DEFAULT_STEPS,
    GRAD_BATCH,
    PROFILE_STEPS,
    SUITE_BATCHES,
    SUITE_PARTS,
    VARIANT_BATCH,
)
from bioimp.errors import BioimpError

# simulate's arguments that a row fixes itself
_FIXED = {"model", "reference", "gains", "n_steps", "backend"}


def check_names(field: str, names: Sequence[str], allowed: Sequence[str]) -> tuple:
    """``names`` as a tuple, if it is non-empty and every name is one of ``allowed``.

    Args:
      field: what the names are called in the error message (e.g. ``"--parts"``).
      names: the chosen names.
      allowed: the known names.

    Returns:
      ``tuple(names)``.

    Raises:
      BioimpError: an unknown name, a name given twice, or none given.
    """
    unknown = [n for n in names if n not in allowed]
    if unknown or not names:
        raise BioimpError(
            f"{field}: unknown {unknown if unknown else '(none given)'}; "
            f"choose from {', '.join(allowed)}"
        )
    repeated = sorted({n for n in names if list(names).count(n) > 1})
    if repeated:  # the part or backend would run, and be reported, twice
        raise BioimpError(f"{field}: {', '.join(repeated)} given more than once")
    return tuple(names)


def check_variants(variants, steps: int, field: str = "variants") -> tuple[dict, ...]:
    """Extra `bioimp.simulate` options, checked before anything runs.

    JSON has no tuples, so list values become tuples (nested checkpoint blocks).

    Args:
      variants: a sequence of dicts of simulate keyword options.
      steps: the control steps they will run (some options depend on it).
      field: what the variants are called in the error message.

    Returns:
      The variants as a tuple of dicts.

    Raises:
      BioimpError: a variant that is not a dict, an unknown option or a bad value.
    """
    params = inspect.signature(sim.simulate).parameters
    known = sorted(set(params) - _FIXED)
    fields = {f.name for f in dataclasses.fields(sim.SimOptions)}
    if isinstance(variants, dict | str) or not isinstance(variants, Sequence):
        raise BioimpError(f"{field}: must be a list of option dicts, got {variants!r}")
    out = []
    for v in variants:
        if not isinstance(v, dict):
            raise BioimpError(f"{field}: each variant must be a dict, got {v!r}")
        unknown = sorted(set(v) - set(known))
        if unknown:
            raise BioimpError(
                f"{field}: unknown simulate option {unknown}; choose from {', '.join(known)}"
            )
        v = {k: tuple(x) if isinstance(x, list) else x for k, x in v.items()}
        try:
            sim.SimOptions(n_steps=steps, **{k: x for k, x in v.items() if k in fields})
        except BioimpError as err:
            raise BioimpError(f"{field}: {err}") from None
        out.append(v)
    return tuple(out)


def _temporary_dir(prefix: str) -> str:
    """A new temporary folder, removed when the process ends."""
    path = tempfile.mkdtemp(prefix=prefix)
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


@dataclasses.dataclass(frozen=True)
class Plan:
    """What the suite's parts read: the workload and every size and setting of `suite`."""

    model: object
    params: object
    batches: tuple[int, ...]
    steps: int
    grad_batch: int
    c_batch: int
    variants: tuple[dict, ...]
    variant_batch: int
    cache_dir: str | None
    profile_dir: str | None
    profile_steps: int
    jax_backends: tuple[str, ...]


# name -> the part's rows, in the order the suite runs them
PARTS: dict[str, Callable[[Plan], Iterator[Row]]] = {}


def _part(name: str):
    """Register a part under ``name``, one of `SUITE_PARTS`."""
    if name not in SUITE_PARTS or name in PARTS:
        raise ValueError(
            f"{name!r} is not a part of SUITE_PARTS, or it is registered twice"
        )

    def register(fn):
        PARTS[name] = fn
        return fn

    return register


@_part("parity")
def _parity(plan: Plan) -> Iterator[Row]:
    """Each JAX backend against the C oracle (`parity.parity_row`)."""
    for backend in plan.jax_backends:
        yield parity.parity_row(
            plan.model, plan.params, parity.PARITY_BATCH, plan.steps, backend
        )


@_part("compile")
def _compile(plan: Plan) -> Iterator[Row]:
    """A cold and a warm persistent cache in fresh processes, at the first of the batches (at
    most `COMPILE_BATCH`)."""
    batch = min(plan.batches[0], COMPILE_BATCH)
    for backend in plan.jax_backends:
        yield from compile_cache_rows(batch, plan.steps, plan.cache_dir, backend)


@_part("forward")
def _forward(plan: Plan) -> Iterator[Row]:
    """The forward run over the batches, each size's backends one after the other."""
    for batch in plan.batches:
        for backend in plan.jax_backends:
            yield throughput.forward_row(
                plan.model, plan.params, batch, plan.steps, backend
            )


@_part("forward-variants")
def _forward_variants(plan: Plan) -> Iterator[Row]:
    """Each variant's forward run at the variant batch (blocks change reverse mode only, so a
    variant of blocks alone has none)."""
    for options in plan.variants:
        if set(options) != {"checkpoint_every"}:
            for backend in plan.jax_backends:
                yield throughput.forward_row(
                    plan.model,
                    plan.params,
                    plan.variant_batch,
                    plan.steps,
                    backend,
                    **options,
                )


@_part("gradient")
def _gradient(plan: Plan) -> Iterator[Row]:
    """The gradient at the gradient batch, and the program without checkpoints compiled
    only."""
    for backend in plan.jax_backends:
        for run, options in ((True, {}), (False, {"checkpoint_every": None})):
            yield throughput.gradient_row(
                plan.model,
                plan.params,
                plan.grad_batch,
                plan.steps,
                run=run,
                backend=backend,
                **options,
            )


@_part("gradient-variants")
def _gradient_variants(plan: Plan) -> Iterator[Row]:
    """Each variant's gradient at the gradient batch."""
    for options in plan.variants:
        for backend in plan.jax_backends:
            yield throughput.gradient_row(
                plan.model,
                plan.params,
                plan.grad_batch,
                plan.steps,
                backend=backend,
                **options,
            )


@_part("profile")
def _profile(plan: Plan) -> Iterator[Row]:
    """Kernel profiles and each step's memory traffic (`profiles.profile_rows`): the forward
    at the first of the batches, the gradient at the gradient batch; per variant or with the
    defaults."""
    for options in plan.variants or ({},):
        for backend in plan.jax_backends:
            yield from profile_rows(
                plan.model,
                plan.params,
                plan.grad_batch,
                plan.profile_steps,
                plan.profile_dir,
                forward_batch=plan.batches[0],
                backend=backend,
                **options,
            )


@_part("fit")
def _fit(plan: Plan) -> Iterator[Row]:
    """The gain fit's gradient and loop at the gradient batch of starts
    (`fitting.fit_rows`)."""
    for backend in plan.jax_backends:
        yield from fitting.fit_rows(plan.grad_batch, plan.steps, backend=backend)


@_part("fit-host")
def _fit_host(plan: Plan) -> Iterator[Row]:
    """The fit loop's own time per iteration at the gradient batch of starts
    (`fitting.fit_host_row`)."""
    yield fitting.fit_host_row(plan.grad_batch)


@_part("plant")
def _plant(plan: Plan) -> Iterator[Row]:
    """The C backend at the C batch and each JAX backend at the first of the batches, each
    with the nominal plant beside one random plant per configuration
    (`throughput.random_plants`)."""
    sizes = [("mujoco", plan.c_batch)] + [
        (b, plan.batches[0]) for b in plan.jax_backends
    ]
    for backend, batch in sizes:
        for plant in (False, True):
            yield throughput.simulate_row(
                plan.model, plan.params, batch, plan.steps, backend, plant=plant
            )


@_part("cpu")
def _cpu(plan: Plan) -> Iterator[Row]:
    """This host's CPUs at the C batch: the C backend beside MuJoCo's rollout, the naive loop
    and the engine alone (`bioimp.bench.host`)."""
    yield from host.ceiling_rows(plan.model, plan.params, plan.c_batch, plan.steps)
    yield host.naive_row(plan.model, plan.params, plan.steps)
    yield host.physics_row(plan.model, plan.c_batch, plan.steps)


def _result(rows: Sequence[Row]) -> dict:
    return {
        "environment": provenance.environment(),
        "results": [r.as_dict() for r in rows],
    }


def run(
    batch: int = DEFAULT_BATCH,
    steps: int = DEFAULT_STEPS,
    backends: Sequence[str] = BENCH_BACKENDS,
    naive_steps: int = DEFAULT_STEPS,
) -> dict:
    """The quick table: one forward row per backend.

    Args:
      batch: configurations (``mjx``, ``mujoco``, ``physics``).
      steps: control steps (``mjx``, ``mujoco``, ``physics``).
      backends: from `BENCH_BACKENDS`.
      naive_steps: control steps of the ``naive`` loop (batch 1).

    Returns:
      ``{"environment": provenance.environment(), "results": [row, ...]}``.

    Raises:
      BioimpError: an unknown backend.
    """
    backends = check_names("backends", backends, BENCH_BACKENDS)
    model, params = reference()
    rows = []
    for backend in backends:
        if backend == "naive":
            rows.append(host.naive_row(model, params, naive_steps))
        elif backend == "physics":
            rows.append(host.physics_row(model, batch, steps))
        elif backend == "rollout":
            rows.append(host.engine_row(model, params, batch, steps))
        else:
            rows.append(throughput.simulate_row(model, params, batch, steps, backend))
    return _result(rows)


def suite(
    batches: Sequence[int] = SUITE_BATCHES,
    steps: int = DEFAULT_STEPS,
    grad_batch: int = GRAD_BATCH,
    c_batch: int = C_BATCH,
    variants: Sequence[dict] = (),
    variant_batch: int = VARIANT_BATCH,
    parts: Sequence[str] = DEFAULT_PARTS,
    cache_dir: str | None = None,
    profile_dir: str | None = None,
    profile_steps: int = PROFILE_STEPS,
    log: Callable[[dict], None] | None = None,
    jax_backends: Sequence[str] = ("mjx",),
) -> dict:
    """The full benchmark in one process on one machine (see BENCHMARKS.md).

    Parts (`SUITE_PARTS`), each over ``jax_backends`` where it times a JAX backend, in the
    order of `PARTS`, whose functions say what each measures: ``parity`` (against the C
    oracle), ``compile`` (cold and warm persistent cache), ``forward`` (over ``batches``),
    ``forward-variants``, ``gradient``, ``gradient-variants``, ``profile``, ``fit``,
    ``fit-host``, ``plant`` (random plants beside the nominal one) and ``cpu`` (the C
    backend, the naive loop and the engine alone).

    Besides its ``options``, each row records ``XLA_FLAGS`` under ``env`` where it is set: XLA
    settings change the program without being simulate options. The process's JAX gets a
    private persistent compilation cache, so the memory analyses re-use the timed runs'
    compilations.

    Args:
      batches: MJX forward batch sizes; the first is the profiled forward's, and (at most
        `COMPILE_BATCH`) the compile rows' batch.
      steps: control steps of every row but the profiles.
      grad_batch: the gradient batch (and the profiled gradient's).
      c_batch: the ``cpu`` part's batch.
      variants: extra `bioimp.simulate` options, e.g. ``{"unroll": 2}`` or
        ``{"static_indexing": "gathers"}``.
      variant_batch: the ``forward-variants`` batch.
      parts: which parts to run, from `SUITE_PARTS`.
      cache_dir: the compile rows' persistent cache (default: a new temporary folder).
      profile_dir: where the profiles' traces go (default: a new temporary folder).
      profile_steps: control steps of the profiled programs.
      log: called with each row (`Row.as_dict`) as soon as it is measured.
      jax_backends: the JAX backends whose rows the parts measure (``"mjx"``, ``"chain"``),
        each size's rows one backend after the other.

    Returns:
      ``{"environment": provenance.environment(), "results": [row, ...]}``.

    Raises:
      BioimpError: an unknown part or a bad variant.
    """
    parts = check_names("parts", parts, SUITE_PARTS)
    variants = check_variants(variants, steps)
    if "fit" in parts:  # its problem runs the fit task, no longer than the task
        fitting.check_steps(steps)
    # the suite compiles into a cache of its own (never the user's), removed when the process ends
    bioimp.enable_compilation_cache(_temporary_dir("bioimp-suite-cache-"))
    if "compile" in parts:
        cache_dir = cache_dir or _temporary_dir("bioimp-cache-")
    if "profile" in parts:
        profile_dir = profile_dir or tempfile.mkdtemp(prefix="bioimp-profile-")
    model, params = reference()
    plan = Plan(
        model,
        params,
        batches=tuple(batches),
        steps=steps,
        grad_batch=grad_batch,
        c_batch=c_batch,
        variants=variants,
        variant_batch=variant_batch,
        cache_dir=cache_dir,
        profile_dir=profile_dir,
        profile_steps=profile_steps,
        jax_backends=tuple(jax_backends),
    )
    rows = []
    for name, rows_of in PARTS.items():
        if name not in parts:
            continue
        for row in rows_of(plan):
            if "XLA_FLAGS" in os.environ:
                row = row.with_extra(env={"XLA_FLAGS": os.environ["XLA_FLAGS"]})
            rows.append(row)
            if log is not None:
                log(row.as_dict())
    return _result(rows)
