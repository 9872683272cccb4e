"""Fitted parameters live in an unconstrained space, mapped onto their bounds.

A parameter with bounds [lo, hi] is optimised as z in R: value = lo + (hi - lo) sigmoid(z) on a
linear scale, exp(log lo + (log hi - log lo) sigmoid(z)) on a log scale (positive gains, whose
natural scale it is: `bioimp.params.Param.natural_scale`). Every z maps inside the bounds, so an
optimiser step can never leave them; the map is smooth, with gradient vanishing only at the
bounds themselves.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from bioimp import _checks, params
from bioimp.errors import BioimpError

SCALES = ("linear", "log")
# values are kept this far (relative to the bound width) inside the bounds when mapped to z
EDGE = 1e-6


@dataclasses.dataclass(frozen=True)
class FitParam:
    """A parameter to fit: a `bioimp.params.Param` of kind ``"gain"``, its bounds and scale.

    Attributes:
      param: the named parameter (``alpha.S0``, ``beta.scale``, ``pi``...).
      lo, hi: the bounds, lo < hi, inside the parameter's own range.
      scale: ``"linear"`` or ``"log"`` (lo > 0).
      init: the starting value of the first start, or None (random within the bounds).
    """

    param: params.Param
    lo: float
    hi: float
    scale: str
    init: float | None = None

    @property
    def name(self) -> str:
        return self.param.name

    def __post_init__(self):
        where = f"parameters.{self.name}"
        if self.param.kind != "gain":
            raise BioimpError(
                f"{where}: only gains are fitted; a task condition or a plant parameter "
                "(model.*) is fixed per fit (a [robust] table samples plants)"
            )
        _checks.choice(self.scale, SCALES, f"{where}.scale")
        if not (np.isfinite(self.lo) and np.isfinite(self.hi) and self.lo < self.hi):
            raise BioimpError(
                f"{where}.bounds: needs finite lo < hi, got [{self.lo:g}, {self.hi:g}]"
            )
        if self.scale == "log" and self.lo <= 0:
            raise BioimpError(
                f"{where}.bounds: a log scale needs lo > 0, got {self.lo:g}"
            )
        self.param.check([self.lo, self.hi], f"{where}.bounds")
        if self.init is not None and not self.lo <= self.init <= self.hi:
            raise BioimpError(
                f"{where}.init: {self.init:g} is outside the bounds "
                f"[{self.lo:g}, {self.hi:g}]"
            )


def _from_unit(p: FitParam, u):
    """The value at ``u`` in [0, 1] of the parameter's scale (numpy)."""
    if p.scale == "log":
        return np.exp(np.log(p.lo) + u * (np.log(p.hi) - np.log(p.lo)))
    return p.lo + u * (p.hi - p.lo)


def _unit(p: FitParam, value):
    if p.scale == "log":
        return (np.log(value) - np.log(p.lo)) / (np.log(p.hi) - np.log(p.lo))
    return (np.asarray(value, float) - p.lo) / (p.hi - p.lo)


def to_z(fit_params, values: np.ndarray) -> np.ndarray:
    """(S, P) values inside the bounds -> (S, P) unconstrained z (numpy)."""
    u = np.stack([_unit(p, values[:, i]) for i, p in enumerate(fit_params)], axis=1)
    u = np.clip(u, EDGE, 1 - EDGE)
    return np.log(u) - np.log1p(-u)


def at_a_bound(fit_params, values: np.ndarray) -> np.ndarray:
    """(S, P) bool: the values `inside` moves, those on or beyond a bound or within ``EDGE``
    of one in the unit interval (where the map's gradient all but vanishes)."""
    values = np.asarray(values, float)
    return np.stack(
        [
            (u < EDGE) | (u > 1 - EDGE)
            for u in (
                _unit(p, np.clip(values[:, i], p.lo, p.hi))
                for i, p in enumerate(fit_params)
            )
        ],
        axis=1,
    )


def inside(fit_params, values: np.ndarray) -> np.ndarray:
    """(S, P) values as the fit starts from them (numpy, float64): each clipped into its bounds
    and then to ``EDGE`` inside them in the unit interval, as `to_z` clips; a value already
    there is returned as it is."""
    out = np.array(values, float)
    edge = at_a_bound(fit_params, out)
    for i, p in enumerate(fit_params):
        u = _unit(p, np.clip(out[:, i], p.lo, p.hi))
        moved = edge[:, i]
        if moved.any():
            back = _from_unit(p, np.clip(u, EDGE, 1 - EDGE))
            out[:, i] = np.where(moved, back, out[:, i])
    return out


def to_values(fit_params, z):
    """(S, P) z -> (S, P) values (jax.numpy; differentiable)."""
    u = jax.nn.sigmoid(z)
    cols = []
    for i, p in enumerate(fit_params):
        if p.scale == "log":
            lo, hi = np.log(p.lo), np.log(p.hi)
            value = jnp.exp(lo + (hi - lo) * u[:, i])
        else:
            value = p.lo + (p.hi - p.lo) * u[:, i]
        cols.append(
            jnp.clip(value, p.lo, p.hi)
        )  # float rounding at the ends stays inside
    return jnp.stack(cols, axis=1)


def random_values(fit_params, n: int, seed: int) -> np.ndarray:
    """(n, P) values drawn uniformly in each parameter's scale, seeded."""
    u = np.random.default_rng(seed).random((n, len(fit_params)))
    return np.stack([_from_unit(p, u[:, i]) for i, p in enumerate(fit_params)], axis=1)
