"""SALib's samplers and estimators, on the unit cube of the parameters (no estimator of our own).

Every method samples u in [0, 1]^D (SALib's problem with unit bounds) and the spec maps u onto each
parameter's range, linearly or in log (`bioimp.sweep.design.from_unit`), so a log-scaled gain is
screened in log space. Indices are then with respect to u: for a linear parameter that is its
value up to the range's width; for a log one, its logarithm.

- ``morris``: Morris's elementary effects (`SALib.sample.morris`, `SALib.analyze.morris`):
  ``trajectories`` x (D + 1) samples on a ``levels``-level grid; per parameter mu* (the mean
  absolute effect), its bootstrap confidence interval, mu and sigma (non-linearity or
  interaction).
- ``sobol``: Saltelli's scheme (`SALib.sample.sobol`, `SALib.analyze.sobol`): ``base_samples``
  x (2 D + 2) samples with second-order indices, else x (D + 2); S1, ST (and S2) with bootstrap
  confidence intervals (``bootstrap`` resamples, 95 %).
- ``dgsm``: ``base_samples`` points of a scrambled Sobol' sequence; the derivatives come from
  autodiff, not from SALib's finite differences, and so does its estimator (`bioimp.sensitivity.dgsm`).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from bioimp import _checks

METHODS = ("morris", "sobol", "dgsm")
CONF_LEVEL = 0.95
# the columns each method reports per parameter, and where its confidence half-width sits
INDICES = {
    "morris": (("mu_star", "mu_star_conf"), ("mu", None), ("sigma", None)),
    "sobol": (("S1", "S1_conf"), ("ST", "ST_conf")),
    "dgsm": (("dgsm", "dgsm_conf"), ("vi", "vi_conf")),
}


# the index a method is summarised by (the CLI's ranking, the heatmap)
MAIN_INDEX = {
    "morris": "mu_star",
    "sobol": "ST",
    "dgsm": "dgsm",
    "local": "elasticity",
}


def select(indices: pa.Table, metric: str, index: str):
    """``(parameters, values (P,), 95 % half-widths (P,), 0 where none)`` of one index."""
    rows = [
        (p, v, c)
        for m, p, i, v, c in zip(
            *(
                indices[k].to_pylist()
                for k in ("metric", "parameter", "index", "value", "conf")
            ),
            strict=True,
        )
        if m == metric and i == index
    ]
    return (
        [r[0] for r in rows],
        np.array([r[1] for r in rows]),
        np.array([r[2] or 0.0 for r in rows]),
    )


def problem(names) -> dict:
    return {
        "num_vars": len(names),
        "names": list(names),
        "bounds": [[0.0, 1.0]] * len(names),
    }


def n_samples(method: str, settings: dict, d: int) -> int:
    if method == "morris":
        return settings["trajectories"] * (d + 1)
    if method == "dgsm":
        return settings["base_samples"]
    per = 2 * d + 2 if settings["second_order"] else d + 2
    return settings["base_samples"] * per


def sample(method: str, names, settings: dict, seed: int) -> np.ndarray:
    """(N, D) unit samples of ``method`` (deterministic in ``seed``)."""
    prob = problem(names)
    if method == "morris":
        from SALib.sample import morris

        return morris.sample(
            prob, settings["trajectories"], num_levels=settings["levels"], seed=seed
        )
    if method == "sobol":
        from SALib.sample import sobol

        return sobol.sample(
            prob,
            settings["base_samples"],
            calc_second_order=settings["second_order"],
            scramble=True,
            seed=seed,
        )
    if method == "dgsm":
        from scipy.stats import qmc

        return qmc.Sobol(d=len(names), scramble=True, seed=seed).random(
            settings["base_samples"]
        )
    raise _checks.not_one_of(method, METHODS, "method")


def analyze(
    method: str, names, settings: dict, u: np.ndarray, y: np.ndarray, seed: int
):
    """SALib's indices of outputs ``y`` (N,) at unit samples ``u`` (N, D): a list of rows
    ``{"parameter", "index", "value", "conf"}`` (``conf`` the 95 % half-width, or None)."""
    prob = problem(names)
    if method == "morris":
        from SALib.analyze import morris

        si = morris.analyze(
            prob,
            u,
            y,
            num_levels=settings["levels"],
            conf_level=CONF_LEVEL,
            num_resamples=settings["bootstrap"],
            seed=seed,
        )
    else:
        from SALib.analyze import sobol

        si = sobol.analyze(
            prob,
            y,
            calc_second_order=settings["second_order"],
            num_resamples=settings["bootstrap"],
            conf_level=CONF_LEVEL,
            # sobol.analyze seeds its bootstrap only for a truthy seed ("if seed:"), so the
            # spec's seed 0 would give new intervals each run; its seed + 1 is always taken
            seed=seed + 1,
        )
    rows = []
    for i, name in enumerate(names):
        for index, conf in INDICES[method]:
            rows.append(
                {
                    "parameter": name,
                    "index": index,
                    "value": float(np.asarray(si[index])[i]),
                    "conf": None if conf is None else float(np.asarray(si[conf])[i]),
                }
            )
    if method == "sobol" and settings["second_order"]:
        s2, s2c = np.asarray(si["S2"]), np.asarray(si["S2_conf"])
        for i, a in enumerate(names):
            for j in range(i + 1, len(names)):
                rows.append(
                    {
                        "parameter": f"{a} x {names[j]}",
                        "index": "S2",
                        "value": float(s2[i, j]),
                        "conf": float(s2c[i, j]),
                    }
                )
    return rows
