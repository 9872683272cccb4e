"""Gain sweeps: a declarative TOML spec, expanded into chunks that each run as one compiled call.

    spec = bioimp.sweep.load_spec("sweeps/quickstart.toml")
    meta = bioimp.sweep.run(spec, "runs/quickstart")         # resumable; --ray for a cluster
    table = bioimp.sweep.results.load("runs/quickstart")     # a pyarrow Table, one row per config

Modules, in the order data flow through them: `spec` (parse and check), `design` (axes to
configurations), `plan` (configurations to batched chunk inputs), `store` (the output directory:
what it may hold, its lock, verified chunk files), `evaluate` (one chunk simulated and scored),
`execute` (chunks to Parquet, locally or through `distributed` on Ray), `results` and `plots`
(reading back).
"""

from bioimp.sweep import design, evaluate, execute, plan, plots, results, spec, store
from bioimp.sweep.execute import run
from bioimp.sweep.spec import load as load_spec

__all__ = [
    "design",
    "evaluate",
    "execute",
    "load_spec",
    "plan",
    "plots",
    "results",
    "run",
    "spec",
    "store",
]
