"""Reading a sweep's results back: one table, the best configurations, the Pareto front."""

from __future__ import annotations

import os

import numpy as np
import pyarrow as pa

from bioimp import _checks
from bioimp.errors import BioimpError
from bioimp.sweep import store


def load(out_dir) -> pa.Table:
    """Every chunk's rows, in config-id order, each chunk verified against its checksum.

    Raises:
      BioimpError: no results, a corrupt chunk (rerun the sweep to recompute it), chunks of
        more than one sweep spec (with no sweep.json to say which is this directory's), or two
        chunks holding the same configuration.
    """
    out_dir = os.fspath(out_dir)
    files = store.chunk_files(out_dir)
    if not files:
        raise BioimpError(
            f"out: no results under {os.path.join(out_dir, store.RESULTS)}"
        )
    meta = store.read_manifest(out_dir)
    spec_hash = None if meta is None else meta["spec_hash"]
    tables = []
    for path in files:
        try:
            tables.append(store.read_chunk(path, spec_hash))
        except store.CorruptChunk as err:
            raise BioimpError(f"{err}; run the sweep again to recompute it") from None
        if (
            spec_hash is None
        ):  # no manifest: every chunk must share the first one's spec
            first = tables[0].schema.metadata or {}
            spec_hash = first.get(store.HASH_KEY, b"").decode() or None
    table = pa.concat_tables([t.replace_schema_metadata(None) for t in tables]).sort_by(
        "config_id"
    )
    ids = table["config_id"].to_numpy()
    if len(ids) > 1 and np.any(ids[1:] == ids[:-1]):
        dup = int(ids[1:][ids[1:] == ids[:-1]][0])
        raise BioimpError(f"out: configuration {dup} is in more than one chunk file")
    return table


def metadata(out_dir) -> dict:
    """The sweep's manifest (sweep.json)."""
    meta = store.read_manifest(os.fspath(out_dir))
    if meta is None:
        path = os.path.join(os.fspath(out_dir), store.MANIFEST)
        raise BioimpError(
            f"out: {path} not found; is {out_dir} a sweep output directory?"
        )
    return meta


def completeness(table: pa.Table, meta: dict) -> str | None:
    """None for a complete sweep, else e.g. ``"partial results: 24 of 64 configurations"``."""
    total = meta.get("n_configs")
    if total is None or table.num_rows >= total:
        return None
    return f"partial results: {table.num_rows} of {total} configurations"


def best(table: pa.Table, k: int = 5) -> pa.Table:
    """The ``k`` configurations of lowest score, failed ones (score inf) left out."""
    if not (_checks.is_integer(k) and k >= 1):
        raise BioimpError(f"k: must be a positive integer, got {k!r}")
    score = table["score"].to_numpy()
    order = np.argsort(score, kind="stable")
    order = order[np.isfinite(score[order])][:k]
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
