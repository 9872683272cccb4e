"""The JAX backends' programs kept on disk as exported StableHLO, so a later process does not
trace them again.

JAX's persistent compilation cache (`bioimp.enable_compilation_cache`) spares a second process
XLA's compile, but not the tracing: the cache's key is the lowered program, so each process
traces the vmapped loop again before it can look the program up, which is seconds (most of a
warm sweep's wait for its first chunk, BENCHMARKS.md). Where that cache is enabled and has a
local directory, `bioimp.simulate` also keeps its program (chain or MJX), exported with
`jax.export`, in
the directory's ``bioimp-programs`` folder. A later process with the same key reads the program
back (milliseconds) and calls it; its compile is then a hit in the compilation cache wherever
JAX stored the compile (it stores those above its time threshold).

The key holds everything the traced program depends on: the backend, the model's content, the
run's static options, the inputs' tree, shapes and dtypes, the platform and device kind, JAX's precision and
promotion settings, the versions of the packages (`bioimp.provenance.versions`) and a digest of
bioimp's own source files. Each file holds a checksum of its program; a file that fails it, or
that JAX cannot read back, is exported again and replaced (atomically, so processes sharing the
cache never read half a file). A folder that cannot be written costs the keeping, with one
warning, not the run. Nothing is evicted: another model, option set, shape or version adds a
file (about 100 kB for the arm's loop); deleting the folder is safe, it fills again as programs
are traced.

The chain backend's Pallas kernels are kept too: their Triton calls have no stability
guarantee across JAX versions, which the key's versions make moot.

Used only in a process with one local device, for concrete inputs placed on it (no default
device set elsewhere). Under `jax.grad`, `jax.jit` or `jax.vmap` the inputs are tracers and
`simulate` traces as before (an exported program carries no derivative). A program JAX cannot
export (a custom call without a stability guarantee, say) is traced in each process, with one
warning.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import warnings

import jax
from jax import export

from bioimp import provenance
from bioimp.sim._inputs import traced

FOLDER = "bioimp-programs"
MAGIC = b"bioimp exported program 1\n"  # then the program's sha256 (hex), a newline, the program
TRACE_SETTINGS = (  # JAX settings that change what a trace produces
    "jax_enable_x64",
    "jax_default_matmul_precision",
    "jax_numpy_dtype_promotion",
    "jax_numpy_rank_promotion",
)
_WARNED: set[str] = set()  # the kinds of warning given in this process, once each
# custom calls JAX does not promise to read back in another version, exported all the same: the
# chain backend's Pallas kernels are Triton calls, and a kept program is read back only by the
# package versions it was exported with, on the same kind of device (both are in its key)
_SAME_VERSIONS_ONLY = (export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton"),)


def directory() -> str | None:
    """The folder programs are kept in, or None: no persistent compilation cache is enabled, or
    its directory is not a local folder."""
    cache = jax.config.jax_compilation_cache_dir
    if not (cache and jax.config.jax_enable_compilation_cache) or "://" in str(cache):
        return None
    return os.path.join(os.fspath(cache), FOLDER)


def usable(args) -> bool:
    """Whether a call with ``args`` runs through a kept program (see the module docstring)."""
    if directory() is None or jax.local_device_count() != 1 or traced(args):
        return False
    if jax.config.jax_default_device is not None:
        return False
    device = jax.devices()[0]  # where the program was exported for
    return all(
        leaf.devices() == {device}
        for leaf in jax.tree_util.tree_leaves(args)
        if isinstance(leaf, jax.Array)
    )


@functools.cache
def _fixed_parts() -> dict:
    """The key's parts that a process cannot change: versions and bioimp's sources."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    digest = hashlib.sha256()
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for name in sorted(f for f in files if f.endswith(".py")):
            path = os.path.join(folder, name)
            digest.update(os.path.relpath(path, root).encode() + b"\0")
            with open(path, "rb") as fh:
                digest.update(fh.read() + b"\0")
    return {"versions": provenance.versions(), "sources": digest.hexdigest()}


def key(identity, leaves, tree) -> str:
    """The program's key: ``identity`` (the caller's description of the program, as a repr)
    with the inputs' tree and avals, the platform and JAX's settings, versions and sources."""
    device = jax.devices()[0]
    parts = {
        "identity": repr(identity),
        "tree": str(tree),
        "avals": [
            (tuple(a.shape), str(a.dtype), bool(getattr(a, "weak_type", False)))
            for a in (jax.typeof(leaf) for leaf in leaves)
        ],
        "platform": device.platform,
        "device": getattr(device, "device_kind", device.platform),
        "config": {name: str(getattr(jax.config, name)) for name in TRACE_SETTINGS},
        **_fixed_parts(),
    }
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def call(fn, identity, args, loaded: dict):
    """``fn(*args)`` through its kept program: read from `directory`, else exported there first.

    Args:
      fn: the jitted program (a function of the pytrees ``args``).
      identity: what, besides ``args``' shapes, makes the program (its repr is part of the key).
      args: the inputs, concrete arrays (`usable`).
      loaded: the caller's table of programs read in this process, key -> jitted call (it goes
        when the caller drops it, as `bioimp.simulate` drops a model's earlier content).

    Returns:
      ``fn(*args)``'s value.
    """
    leaves, tree = jax.tree_util.tree_flatten(args)
    # committed to the device, as the program's own outputs are: a fresh (uncommitted) input
    # and an output fed back (a fit's next starts) would otherwise each compile the program
    leaves = jax.device_put(leaves, jax.devices()[0])
    name = key(identity, leaves, tree)
    run = loaded.get(name)
    if run is None:
        path = os.path.join(directory(), name[:40] + ".jaxexport")
        run = loaded[name] = _program(fn, tree, leaves, path)
    return run(*leaves)


def _program(fn, tree, leaves, path: str):
    """A jitted function of ``leaves``: the program in ``path``, else ``fn`` exported and written
    there first; ``fn`` as traced here (with one warning) where JAX cannot export it."""
    program = _read(path)
    if program is None:
        flat = jax.jit(lambda *xs: fn(*jax.tree_util.tree_unflatten(tree, xs)))
        flat.trace(*leaves)  # the program's own errors are raised here, as by fn
        try:  # the export reuses that trace
            exported = export.export(flat, disabled_checks=_SAME_VERSIONS_ONLY)
            body = bytes(exported(*leaves).serialize())
        except Exception as err:
            _warn_once(
                "export",
                f"the simulation program could not be kept on disk ({type(err).__name__}: "
                f"{err}); each process traces it again",
            )
            return flat
        program = export.deserialize(bytearray(body))  # what a later process runs
        try:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            provenance.write_bytes(path, MAGIC + _sha(body).encode() + b"\n" + body)
        except OSError as err:
            _warn_once(
                "write",
                f"the simulation program could not be written to {os.path.dirname(path)} "
                f"({err}); later processes trace it again",
            )
    return jax.jit(program.call)


def _read(path: str):
    """The program in ``path``, or None where there is none, or it fails its checksum or JAX
    cannot read it."""
    try:
        with open(path, "rb") as fh:
            blob = fh.read()
    except OSError:
        return None
    head = len(MAGIC) + 65
    if len(blob) < head or not blob.startswith(MAGIC):
        return None
    body = blob[head:]
    if blob[len(MAGIC) : head - 1].decode("ascii", "replace") != _sha(body):
        return None
    try:
        return export.deserialize(bytearray(body))
    except Exception:  # written by a JAX that reads differently: export it again
        return None


def _warn_once(kind: str, message: str) -> None:
    if kind not in _WARNED:
        _WARNED.add(kind)
        warnings.warn(message, stacklevel=6)


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()
