"""bioimp: biomimetic impedance adaptation on a DMP reference, simulated for many gains at once.

Implements Zeng et al., "Learning compliant robotic movements based on biomimetic motor
adaptation": stage 1, the discrete DMP (`bioimp.dmp`, Eqs. 1-6); stage 2, the adaptation law
(`bioimp.adaptation`, Eqs. 8-26) in the closed loop (`bioimp.simulate`) on the arm models
(`bioimp.robots`), scored by `bioimp.metrics`.
"""

from bioimp import _xla

_xla.configure()  # before anything imports jax's backends

import importlib

from bioimp._xla import enable_compilation_cache
from bioimp.errors import BioimpError

__version__ = "0.1.0"
# loaded on first use (PEP 562), so a command that computes nothing does not import JAX
_SUBMODULES = (
    "adaptation",
    "demos",
    "dmp",
    "fit",
    "metrics",
    "params",
    "reproduce",
    "robots",
    "sensitivity",
    "sim",
    "sweep",
    "tasks",
)
_FROM_SIM = ("SimResult", "simulate")
__all__ = [
    "BioimpError",
    "SimResult",
    "__version__",
    "adaptation",
    "demos",
    "dmp",
    "enable_compilation_cache",
    "fit",
    "metrics",
    "params",
    "reproduce",
    "robots",
    "sensitivity",
    "sim",
    "simulate",
    "sweep",
    "tasks",
]


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"bioimp.{name}")
    if name in _FROM_SIM:
        return getattr(importlib.import_module("bioimp.sim"), name)
    raise AttributeError(f"module 'bioimp' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
