"""XLA configuration that must happen before JAX initialises its backends.

Vmapped MJX on XLA:CPU runs up to 1000x slower with XLA's CPU fusion emitters on, so bioimp turns
them off (``--xla_cpu_use_fusion_emitters=false``) for every run; the flag only affects the CPU
backend. A value the user already put in ``XLA_FLAGS`` is left alone.

XLA aborts the process on a flag it does not know, and jaxlib 0.11 no longer has this one (jax
0.11.2 with CUDA aborts on it), so the flag is added only for jaxlib versions that define it:
0.4.36 up to, not including, 0.11 (CI's CPU stack is jaxlib 0.10.2). The version is read from the
package metadata, without importing jax.

Also here, as they concern JAX's configuration: the precision JAX (and so MJX and the chain
backend) computes in, as outputs record it (`mjx_precision`, `jax_precision`, `mjx_dtype`).
"""

import os
import sys
import warnings
from importlib import metadata

CPU_FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"
FLAG_VERSIONS = (
    (0, 4, 36),
    (0, 11, 0),
)  # [first, last) jaxlib releases that know the flag


def _version_tuple(text: str) -> tuple[int, ...]:
    parts = []
    for piece in text.split(".")[:3]:
        digits = "".join(ch for ch in piece if ch.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


def jaxlib_knows_flag(version: str | None = None) -> bool:
    """Whether this jaxlib's XLA defines the CPU fusion-emitter flag."""
    if version is None:
        try:
            version = metadata.version("jaxlib")
        except metadata.PackageNotFoundError:
            return False
    first, stop = FLAG_VERSIONS
    return first <= _version_tuple(version) < stop


def _jax_backends_initialised() -> bool:
    xla_bridge = sys.modules.get("jax._src.xla_bridge")
    return bool(getattr(xla_bridge, "_backends", None))


def configure() -> None:
    """Add the CPU fusion flag to ``XLA_FLAGS`` unless the user chose a value or XLA lacks it."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags or not jaxlib_knows_flag():
        return
    os.environ["XLA_FLAGS"] = f"{flags} {CPU_FUSION_FLAG}".strip()
    if _jax_backends_initialised():
        warnings.warn(
            "JAX was initialised before bioimp was imported, so XLA_FLAGS="
            f"{CPU_FUSION_FLAG} could not take effect; vmapped MJX on the CPU may run "
            "far slower. Import bioimp before using jax, or set the flag yourself.",
            stacklevel=3,
        )


DEFAULT_CACHE_DIR = os.path.join(
    os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "bioimp", "jax"
)


def enable_compilation_cache(path: str | None = None) -> str:
    """Turn on JAX's persistent compilation cache, so a second run does not recompile.

    The directory is ``path``, else ``$BIOIMP_CACHE_DIR``, else ``~/.cache/bioimp/jax``. Programs
    that compile in under a second are not stored. While a cache is set, `bioimp.simulate` also
    keeps the traced programs of its concrete calls, and a fit its step, in a process with one
    device in the cache's ``bioimp-programs`` folder (`bioimp.sim._programs`), so a later
    process skips tracing them too. Returns the directory used.
    """
    import jax

    path = path or os.environ.get("BIOIMP_CACHE_DIR") or DEFAULT_CACHE_DIR
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def ensure_compilation_cache() -> str:
    """The persistent compilation cache a run compiles into: a directory already set (by
    `enable_compilation_cache`, ``jax.config`` or ``$JAX_COMPILATION_CACHE_DIR``) is kept as it
    is, with its thresholds; else `enable_compilation_cache()`'s. Returns the directory."""
    import jax

    return jax.config.jax_compilation_cache_dir or enable_compilation_cache()


def mjx_precision() -> str | None:
    """``"float64"`` where JAX runs in double precision (``JAX_ENABLE_X64``), and so do MJX's
    programs; None for MJX's default, float32."""
    import jax

    return "float64" if jax.config.jax_enable_x64 else None


def jax_precision() -> str:
    """``"float64"`` or ``"float32"``: JAX's precision as outputs record it."""
    return mjx_precision() or "float32"


def mjx_dtype():
    """The float dtype of MJX's programs (`mjx_precision`): float64 or float32."""
    import jax.numpy as jnp

    return jnp.float64 if mjx_precision() else jnp.float32
