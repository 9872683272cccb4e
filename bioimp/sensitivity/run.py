"""A sensitivity study's output directory (`bioimp sensitivity SPEC --out DIR`).

    OUT/samples/           the samples as a sweep directory (`bioimp.sweep.store`: chunked,
                           verified, resumable; `bioimp plot OUT/samples` draws it)
    OUT/indices.parquet    one row per metric, parameter and index: value and 95 % half-width
    OUT/indices.csv        the same as text
    OUT/sensitivity.json   spec, hash, method and settings, samples, per metric what was analysed
                           or refused and how many samples diverged, versions, device, timings
    OUT/<method>.png       Morris mu*-sigma per metric, or Sobol S1/ST bars with their intervals
    OUT/heatmap.png        parameters x metrics (Morris mu* normalised per metric, Sobol ST)
    OUT/spec.toml          the spec as given

Diverged samples: SALib's estimators need every sample's output. Per metric, the samples whose
value is not finite (a diverged run's metrics are NaN; a failed run's score is inf) are counted;
above ``max_diverged`` (a fraction of the samples, default 0) the metric is not analysed and the
study says so (``status = "refused"``); at or below it, those values are set to the largest finite
value of the metric (a diverged configuration ranks as the worst one seen) and the count is
reported beside the indices. NaN never reaches SALib.
"""

from __future__ import annotations

import io
import os
import time

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from bioimp import provenance
from bioimp.errors import BioimpError
from bioimp.sensitivity import methods
from bioimp.sensitivity.spec import SensitivitySpec
from bioimp.sweep import execute, results

SAMPLES = "samples"
OWNED = (
    "indices.parquet",
    "indices.csv",
    "sensitivity.json",
    "morris.png",
    "sobol.png",
    "heatmap.png",
    "spec.toml",
)


def _check_dir(out_dir: str, overwrite: bool) -> None:
    if not os.path.exists(out_dir):
        return
    if not os.path.isdir(out_dir):
        raise BioimpError(f"out: {out_dir} exists and is not a directory")
    entries = sorted(os.listdir(out_dir))
    foreign = [e for e in entries if e not in OWNED and e != SAMPLES]
    if foreign:
        raise BioimpError(
            f"out: {out_dir} holds {', '.join(foreign)}, which a sensitivity study does not "
            "write; use another --out"
        )
    if "sensitivity.json" in entries and not overwrite:
        raise BioimpError(
            f"out: {out_dir} holds a finished study; give --overwrite to replace it"
        )


def prepared(values: np.ndarray, max_diverged: float):
    """``(values with non-finite ones capped, count, refused reason or None)`` (module doc)."""
    bad = ~np.isfinite(values)
    count = int(bad.sum())
    if count and count > max_diverged * len(values):
        return (
            None,
            count,
            (
                f"{count} of {len(values)} samples diverged or failed (non-finite), more than "
                f"max_diverged = {max_diverged:g} of them"
            ),
        )
    if count == len(values):
        return None, count, "every sample diverged or failed"
    out = values.copy()
    out[bad] = np.max(values[~bad]) if count else 0.0
    return out, count, None


def analyze(spec: SensitivitySpec, table: pa.Table) -> tuple[list, dict]:
    """Indices rows and a per-metric report from the samples' rows (config-id order)."""
    ids = table["config_id"].to_numpy()
    if len(ids) != len(spec.unit) or np.any(ids != np.arange(len(spec.unit))):
        raise BioimpError(
            f"samples: {len(ids)} of {len(spec.unit)} samples are there; run the study again "
            "to compute the rest"
        )
    rows, report = [], {}
    for metric in spec.metrics:
        y, count, refused = prepared(
            table[metric].to_numpy().astype(float), spec.max_diverged
        )
        report[metric] = {"diverged": count, "samples": len(ids)}
        if refused:
            report[metric].update(status="refused", reason=refused)
            continue
        got = methods.analyze(
            spec.method, spec.names, spec.settings, spec.unit, y, spec.sweep.seed
        )
        rows += [{"metric": metric, **r, "diverged": count} for r in got]
        report[metric]["status"] = "analysed"
    return rows, report


def run(
    spec: SensitivitySpec,
    out_dir,
    *,
    backend: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    plots: bool = True,
    evaluator=None,
    log=None,
) -> dict:
    """Evaluate the spec's samples (as a sweep, into OUT/samples) and write the indices.

    ``evaluator`` replaces the simulator for a chunk (`bioimp.sweep.execute.run`), e.g. a model
    function whose indices are known.
    """
    out_dir = os.path.abspath(os.fspath(out_dir))
    _check_dir(out_dir, overwrite)
    t0 = time.perf_counter()
    if spec.method == "local":
        return _run_local(spec, out_dir, plots, t0)
    manifest = execute.run(
        spec.sweep,
        os.path.join(out_dir, SAMPLES),
        backend=backend,
        overwrite=overwrite,
        progress=progress,
        evaluator=evaluator,
        log=log,
    )
    evaluated_s = time.perf_counter() - t0
    table = results.load(os.path.join(out_dir, SAMPLES))
    rows, report = analyze(spec, table)
    meta = {
        "spec_hash": spec.hash(),
        "spec": spec.to_json(),
        "inputs": spec.sweep.inputs,
        "seed": spec.sweep.seed,
        "method": spec.method,
        "settings": spec.settings,
        "parameters": spec.names,
        "samples": int(len(spec.unit)),
        "backend": manifest["backend"],
        "n_steps": manifest["n_steps"],
        "metrics": report,
        "evaluation_wall_s": evaluated_s,
        "samples_wall_s": manifest.get("wall_s"),
        "environment": provenance.environment(),
    }
    return _write(spec, out_dir, rows, meta, plots)


def _run_local(spec, out_dir, plots, t0) -> dict:
    from bioimp.sensitivity import local

    rows, nominal = local.elasticities(spec)
    rows = [{**r, "diverged": 0} for r in rows]
    _, n_steps = local.metric_function(spec)
    meta = {
        "spec_hash": spec.hash(),
        "spec": spec.to_json(),
        "inputs": spec.sweep.inputs,
        "method": "local",
        "parameters": spec.names,
        "nominal_values": local.nominal_values(spec),
        "nominal_metrics": nominal,
        "samples": 0,
        "backend": "mjx",
        "n_steps": n_steps,
        "metrics": {m: {"status": "analysed", "diverged": 0} for m in spec.metrics},
        "evaluation_wall_s": time.perf_counter() - t0,
        "environment": provenance.environment(),
    }
    return _write(spec, out_dir, rows, meta, plots)


def _write(spec, out_dir, rows, meta, plots) -> dict:
    os.makedirs(out_dir, exist_ok=True)
    keys = ("metric", "parameter", "index", "value", "conf", "diverged")
    columns = {k: [r[k] for r in rows] for k in keys}
    indices = pa.table(
        {
            "metric": pa.array(columns["metric"], pa.string()),
            "parameter": pa.array(columns["parameter"], pa.string()),
            "index": pa.array(columns["index"], pa.string()),
            "value": pa.array(columns["value"], pa.float64()),
            "conf": pa.array(columns["conf"], pa.float64()),
            "diverged": pa.array(columns["diverged"], pa.int64()),
        }
    )
    buffer = io.BytesIO()
    pq.write_table(indices, buffer)
    provenance.write_bytes(os.path.join(out_dir, "indices.parquet"), buffer.getvalue())
    text = io.BytesIO()
    pacsv.write_csv(indices, text)
    provenance.write_bytes(os.path.join(out_dir, "indices.csv"), text.getvalue())
    if spec.text:
        provenance.write_text(os.path.join(out_dir, "spec.toml"), spec.text)
    if plots and rows:
        from bioimp.sensitivity import plots as drawing

        drawing.draw(spec, indices, out_dir)
    provenance.write_json(os.path.join(out_dir, "sensitivity.json"), meta)
    meta["indices"] = indices
    return meta
