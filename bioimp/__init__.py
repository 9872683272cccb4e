"""bioimp: biomimetic impedance adaptation on a DMP reference, simulated for many gains at once.

Implements Zeng et al., "Learning compliant robotic movements based on biomimetic motor adaptation":
stage 1, the discrete DMP (`bioimp.dmp`, Eqs. 1-6); the arm models (`bioimp.robots`).
"""

from bioimp import _xla

_xla.configure()  # before anything imports jax's backends

from bioimp import demos, dmp, robots
from bioimp.errors import BioimpError

__version__ = "0.1.0"
__all__ = ["BioimpError", "__version__", "demos", "dmp", "robots"]
