"""Expanding a spec's axes into configurations: grid, random, Sobol and Latin-hypercube designs.

Every design maps unit-cube samples u in [0, 1) to axis values: a range axis linearly or
log-linearly, a values axis by picking ``values[floor(u * len)]``. Sobol and LHS come from
`scipy.stats.qmc` (Sobol scrambled, seeded); random is numpy's PCG64 with the spec's seed. The
result is deterministic in (spec, seed).
"""

from __future__ import annotations

import numpy as np
from scipy.stats import qmc

from bioimp.sweep.spec import Axis, SweepSpec, design_size


def grid_values(axis: Axis) -> np.ndarray:
    if axis.values is not None:
        return np.asarray(axis.values, float)
    lo, hi = axis.range
    if axis.scale == "log":
        return np.geomspace(lo, hi, axis.num)
    return np.linspace(lo, hi, axis.num)


def from_unit(axis: Axis, u: np.ndarray) -> np.ndarray:
    """Axis values for unit samples ``u`` in [0, 1)."""
    if axis.values is not None:
        vals = np.asarray(axis.values, float)
        return vals[np.minimum((u * len(vals)).astype(int), len(vals) - 1)]
    lo, hi = axis.range
    if axis.scale == "log":
        return np.exp(np.log(lo) + u * (np.log(hi) - np.log(lo)))
    return lo + u * (hi - lo)


def unit_samples(design: str, n: int, dims: int, seed: int) -> np.ndarray:
    if design == "random":
        return np.random.default_rng(seed).random((n, dims))
    if design == "sobol":
        return qmc.Sobol(d=dims, scramble=True, seed=seed).random(n)
    if design == "lhs":
        return qmc.LatinHypercube(d=dims, seed=seed).random(n)
    raise ValueError(design)


def expand(spec: SweepSpec) -> dict[str, np.ndarray]:
    """{axis name: (N,) values}, one entry per configuration, in config-id order."""
    if spec.design == "points":  # given by code (`bioimp.sensitivity`'s samples)
        return {a.name: np.asarray(spec.points[a.name], float) for a in spec.axes}
    if spec.design == "grid":  # the Cartesian product, the last axis varying fastest
        columns = [grid_values(a) for a in spec.axes]
        mesh = np.meshgrid(*columns, indexing="ij")
        points = np.stack([m.reshape(-1) for m in mesh], axis=1)
    else:
        u = unit_samples(spec.design, spec.samples, len(spec.axes), spec.seed)
        points = np.stack(
            [from_unit(a, u[:, i]) for i, a in enumerate(spec.axes)], axis=1
        )
    return {a.name: points[:, i] for i, a in enumerate(spec.axes)}


def n_configs(spec: SweepSpec) -> int:
    return design_size(spec.axes, spec.design, spec.samples)
