"""Global sensitivity of a task's metrics to its gains, conditions and plant (SALib).

    spec = bioimp.sensitivity.spec.load("studies/pouring_morris.toml")
    study = bioimp.sensitivity.run(spec, "runs/pouring_morris")   # `bioimp sensitivity`

SALib samples the unit cube of the parameters and estimates the indices (`methods`: Morris
screening, Sobol indices with bootstrap intervals); the samples are evaluated by the sweep
machinery, as one sweep of "points" (`run`); diverged samples are counted and handled by one
stated policy (`run`'s docstring). Modules: `spec`, `methods`, `run`, `plots`.
"""

from bioimp.sensitivity import methods, plots, spec
from bioimp.sensitivity import run as run_module
from bioimp.sensitivity.run import analyze, run

__all__ = ["analyze", "methods", "plots", "run", "run_module", "spec"]
