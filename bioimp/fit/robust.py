"""Robust fitting: every start's loss over a set of sampled plants (the arm the controller does
not know exactly, `bioimp.sim.plant_params`), aggregated into one number.

    [robust]                               # in a fit spec
    plants = 8                             # plants sampled once (the spec's seed), shared by starts
    aggregate = "cvar"                     # "mean", "cvar" or "worst"
    cvar_alpha = 0.25                      # cvar: the mean of the worst ceil(alpha * plants)
    "model.mass_scale" = { range = [0.8, 1.25] }          # named as sweep axes (`bioimp.params`)
    "model.payload_mass" = { range = [0.0, 1.0] }
    "model.friction.W1" = { range = [0.0, 0.3], scale = "log" }   # uniform, or log-uniform

The plants are drawn once, uniformly in each range (in log for ``scale = "log"``), from
``numpy.random.default_rng(seed)``, so every iteration and every start sees the same set: the
fitted gains minimise a fixed sample's mean, CVaR or worst case, not a noisy estimate of it. Each
iteration simulates starts x plants configurations in one batched call. CVaR and the worst case
take a subgradient: the gradient of the plants that are the worst ones at that point.
"""

from __future__ import annotations

import dataclasses
import fractions
import math

import jax.numpy as jnp
import numpy as np

from bioimp import _checks, params, robots, sim
from bioimp.errors import BioimpError

AGGREGATES = ("mean", "cvar", "worst")
KEYS = {"plants", "aggregate", "cvar_alpha"}
RANGE_KEYS = {"range", "scale"}
MAX_PLANTS = 4096


@dataclasses.dataclass(frozen=True, eq=False)
class Robust:
    """A fixed sample of plants and how a start's losses over them become one.

    Attributes:
      plants: `bioimp.sim.PlantParams` with a leading (M,) axis, float64.
      aggregate: one of `AGGREGATES`.
      cvar_alpha: the worst fraction ``cvar`` averages.
      names: the sampled ``model.*`` parameters; values: name -> (M,) the draws.
      ranges: name -> (lo, hi, scale), as given.
    """

    plants: sim.PlantParams
    aggregate: str
    cvar_alpha: float
    names: tuple
    values: dict
    ranges: dict

    @property
    def n_plants(self) -> int:
        return len(next(iter(self.values.values())))

    def to_json(self) -> dict:
        return {
            "plants": self.n_plants,
            "aggregate": self.aggregate,
            "cvar_alpha": self.cvar_alpha,
            "ranges": {k: list(v) for k, v in self.ranges.items()},
            "values": {k: [float(x) for x in v] for k, v in self.values.items()},
        }


def reduce(per_plant, how: str, alpha: float, xp):
    """(S, M) losses -> (S,): their mean, CVaR_alpha (the mean of the worst ceil(alpha M)) or
    maximum. ceil(alpha M) is taken of alpha as written (its shortest decimal), so that 0.28 of
    25 plants is 7, not the 8 that 0.28 * 25 = 7.000000000000001 would give."""
    if how == "mean":
        return xp.mean(per_plant, axis=1)
    if how == "worst":
        return _worst(per_plant, xp)
    k = worst_count(alpha, per_plant.shape[1])
    worst = -xp.sort(-per_plant, axis=1)[:, :k]
    return xp.mean(worst, axis=1)


def _worst(per_plant, xp):
    """The largest loss of each row, differentiated through the plant it is (the first of
    equal ones).

    `jax.numpy.max`'s derivative finds the maximal elements by comparing each with the maximum
    for equality. XLA may compute the losses again for that comparison in another fusion,
    rounded differently in float32 (their multiply-adds contracted otherwise), and then no
    element compares equal and the derivative is 0 / 0 or x / 0. An index and a gather have no
    such comparison."""
    if xp is np:
        return np.max(per_plant, axis=1)
    pick = jnp.argmax(per_plant, axis=1)
    return jnp.take_along_axis(per_plant, pick[:, None], axis=1)[:, 0]


def worst_count(alpha: float, n_plants: int) -> int:
    """ceil(alpha M), at least 1, of alpha's shortest decimal (`reduce`)."""
    return max(1, math.ceil(fractions.Fraction(repr(float(alpha))) * n_plants))


def from_table(table: dict, model, seed: int) -> Robust:
    """The ``[robust]`` table of a fit spec, checked and sampled.

    Raises:
      BioimpError: naming the key for anything wrong.
    """
    if not isinstance(table, dict):
        raise BioimpError(
            'robust: must be a table, e.g. plants = 8, "model.mass_scale" = ...'
        )
    n = _checks.number(table.get("plants", 8), "robust.plants", integer=True)
    if not 1 <= n <= MAX_PLANTS:
        raise BioimpError(f"robust.plants: must be in [1, {MAX_PLANTS}], got {n}")
    how = table.get("aggregate", "mean")
    _checks.choice(how, AGGREGATES, "robust.aggregate")
    if "cvar_alpha" in table and how != "cvar":
        raise BioimpError(
            f'robust.cvar_alpha: applies to aggregate = "cvar" only, and aggregate is '
            f'{how!r}; drop cvar_alpha or set aggregate = "cvar"'
        )
    alpha = _checks.number(table.get("cvar_alpha", 0.25), "robust.cvar_alpha")
    if not 0 < alpha <= 1:
        raise BioimpError(f"robust.cvar_alpha: must be in (0, 1], got {alpha:g}")
    joint_names = robots.joint_names(model)
    body_names = robots.body_names(model)
    ranges, param_list = {}, []
    for name, spec in table.items():
        if name in KEYS:
            continue
        where = f"robust.{name}"
        if not name.startswith(
            "model."
        ):  # a misspelt key, or a gain: say what belongs here
            raise BioimpError(
                f"{where}: unknown key; the table takes {', '.join(sorted(KEYS))} and plant "
                'parameters (model.*, e.g. "model.mass_scale" = { range = [0.8, 1.25] })'
            )
        param = params.parse(name, joint_names, where, body_names)
        if not isinstance(spec, dict) or set(spec) - RANGE_KEYS or "range" not in spec:
            raise BioimpError(
                f'{where}: must be {{ range = [lo, hi] }}, scale = "log" optional'
            )
        r = spec["range"]
        if not isinstance(r, list) or len(r) != 2:
            raise BioimpError(f"{where}.range: must be [lo, hi]")
        lo, hi = (_checks.number(v, f"{where}.range") for v in r)
        if not lo <= hi:
            raise BioimpError(f"{where}.range: needs lo <= hi, got [{lo:g}, {hi:g}]")
        scale = spec.get("scale", "linear")
        _checks.choice(scale, ("linear", "log"), f"{where}.scale")
        if scale == "log" and lo <= 0:
            raise BioimpError(f"{where}.range: a log range needs lo > 0, got {lo:g}")
        param.check([lo, hi], f"{where}.range")
        ranges[name] = (lo, hi, scale)
        param_list.append(param)
    params.refuse_overlaps((f"robust.{p.name}", p) for p in param_list)
    if not param_list:
        raise BioimpError(
            'robust: name at least one plant parameter, e.g. "model.mass_scale" = '
            "{ range = [0.8, 1.25] }"
        )
    rng = np.random.default_rng(seed)
    u = rng.random((n, len(param_list)))
    values = {}
    for i, (name, (lo, hi, scale)) in enumerate(ranges.items()):
        if scale == "log":
            values[name] = np.exp(np.log(lo) + u[:, i] * (np.log(hi) - np.log(lo)))
        else:
            values[name] = lo + u[:, i] * (hi - lo)
    kwargs = params.plant_inputs(param_list, values, model)
    plants = sim.plant_params(model, (n,), **kwargs)
    return Robust(plants, how, float(alpha), tuple(ranges), values, ranges)
