"""XLA configuration that must happen before JAX initialises its backends.

Vmapped MJX on XLA:CPU runs up to 1000x slower with XLA's fusion emitters on, so bioimp turns them off
(``--xla_cpu_use_fusion_emitters=false``). The flag only affects the CPU backend, so it is set for
every run; a value the user already put in ``XLA_FLAGS`` is left alone.
"""

import os
import sys
import warnings

CPU_FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _jax_backends_initialised() -> bool:
    xla_bridge = sys.modules.get("jax._src.xla_bridge")
    return bool(getattr(xla_bridge, "_backends", None))


def configure() -> None:
    """Add the CPU fusion flag to ``XLA_FLAGS`` unless the user chose a value for it."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags:
        return
    os.environ["XLA_FLAGS"] = f"{flags} {CPU_FUSION_FLAG}".strip()
    if _jax_backends_initialised():
        warnings.warn(
            "JAX was initialised before bioimp was imported, so XLA_FLAGS="
            f"{CPU_FUSION_FLAG} could not take effect; vmapped MJX on the CPU may run "
            "far slower. Import bioimp before using jax, or set the flag yourself.",
            stacklevel=3,
        )
