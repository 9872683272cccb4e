"""Reading a sweep's results back: one table, the best configurations, the Pareto front."""

from __future__ import annotations

import glob
import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bioimp.errors import BioimpError
from bioimp.sweep.execute import RESULTS


def load(out_dir) -> pa.Table:
    """Every chunk's rows, in config-id order."""
    files = sorted(
        glob.glob(os.path.join(os.fspath(out_dir), RESULTS, "chunk-*.parquet"))
    )
    if not files:
        raise BioimpError(f"out: no results under {os.path.join(out_dir, RESULTS)}")
    table = pa.concat_tables([pq.read_table(f) for f in files])
    return table.sort_by("config_id")


def metadata(out_dir) -> dict:
    path = os.path.join(os.fspath(out_dir), "sweep.json")
    if not os.path.exists(path):
        raise BioimpError(
            f"out: {path} not found; is {out_dir} a sweep output directory?"
        )
    with open(path) as fh:
        return json.load(fh)


def best(table: pa.Table, k: int = 5) -> pa.Table:
    order = np.argsort(table["score"].to_numpy(), kind="stable")[:k]
    return table.take(order)


def pareto_front(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Indices of the points not dominated in (x, y), both minimised, sorted by x."""
    ok = np.flatnonzero(np.isfinite(x) & np.isfinite(y))
    order = ok[np.lexsort((y[ok], x[ok]))]
    front, best_y = [], np.inf
    for i in order:
        if y[i] < best_y:
            front.append(i)
            best_y = y[i]
    return np.asarray(front, int)


def axis_columns(meta: dict) -> list[str]:
    return [a["name"] for a in meta["spec"]["axes"]]


def format_best(table: pa.Table, axes: list[str], k: int = 5) -> str:
    top = best(table, k)
    cols = ["config_id", *axes, "rmse", "effort", "score"]
    widths = [max(len(c), 10) for c in cols]
    lines = ["  ".join(f"{c:>{w}}" for c, w in zip(cols, widths, strict=True))]
    for row in top.select(cols).to_pylist():
        cells = [
            f"{row[c]:>{w}d}" if isinstance(row[c], int) else f"{row[c]:>{w}.4g}"
            for c, w in zip(cols, widths, strict=True)
        ]
        lines.append("  ".join(cells))
    return "\n".join(lines)
