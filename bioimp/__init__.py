"""bioimp: biomimetic impedance adaptation on a DMP reference, simulated for many gains at once.

Implements Zeng et al., "Learning compliant robotic movements based on biomimetic motor
adaptation": stage 1, the discrete DMP (`bioimp.dmp`, Eqs. 1-6); stage 2, the adaptation law
(`bioimp.adaptation`, Eqs. 8-26) in the closed loop (`bioimp.simulate`) on the arm models
(`bioimp.robots`), scored by `bioimp.metrics`.
"""

from bioimp import _xla

_xla.configure()  # before anything imports jax's backends

from bioimp import adaptation, demos, dmp, metrics, robots, sim
from bioimp._xla import enable_compilation_cache
from bioimp.errors import BioimpError
from bioimp.sim import SimResult, simulate

__version__ = "0.1.0"
__all__ = [
    "BioimpError",
    "SimResult",
    "__version__",
    "adaptation",
    "demos",
    "dmp",
    "enable_compilation_cache",
    "metrics",
    "robots",
    "sim",
    "simulate",
]
