"""What a fit minimises: the sweep's score plus optional terms, from the simulator's own metrics.

    loss = tracking * rmse + effort * effort + max_error * max_abs_error
           + stiffness * mean over joints of stiffness_mean + saturation * saturation

(`bioimp.metrics` defines each metric; rad, (N m)^2, rad, N m/rad, a fraction of the steps). With
``max_error = stiffness = saturation = 0`` it is the sweep score, so a fit and a sweep of the same
task rank gains alike. ``saturation`` is a count of steps and has no gradient: it changes the
reported loss (and so early stopping and the choice of the best start), not the descent.
"""

from __future__ import annotations

import math

from bioimp import _checks
from bioimp.errors import BioimpError

TERMS = ("tracking", "effort", "max_error", "stiffness", "saturation")
DEFAULT_WEIGHTS = {"tracking": 1.0, "effort": 0.0}


def weights(given: dict | None) -> dict:
    """All of `TERMS` with ``given`` on top; each >= 0, not all zero."""
    out = {t: 0.0 for t in TERMS} | DEFAULT_WEIGHTS | dict(given or {})
    extra = sorted(set(out) - set(TERMS))
    if extra:
        raise BioimpError(
            f"loss: unknown term(s) {', '.join(extra)}; allowed: {', '.join(TERMS)}"
        )
    for name, w in out.items():
        if not (_checks.is_number(w) and 0 <= w < math.inf):
            raise BioimpError(f"loss.{name}: must be a finite number >= 0, got {w!r}")
    if not any(out.values()):
        raise BioimpError("loss: the weights are all zero; set tracking = 1.0 at least")
    return {k: float(v) for k, v in out.items()}


def of(metrics: dict, w: dict, xp):
    """The loss of each configuration, shape ``batch``, from `bioimp.simulate`'s metrics."""
    total = w["tracking"] * metrics["rmse"] + w["effort"] * metrics["effort"]
    if w["max_error"]:
        total = total + w["max_error"] * metrics["max_abs_error"]
    if w["stiffness"]:
        total = total + w["stiffness"] * xp.mean(metrics["stiffness_mean"], axis=-1)
    if w["saturation"]:
        total = total + w["saturation"] * metrics["saturation"]
    return total
