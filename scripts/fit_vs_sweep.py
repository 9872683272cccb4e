"""The pouring fit against the Sobol sweep over the same parameters and bounds (README, BENCHMARKS).

    python scripts/fit_vs_sweep.py SWEEP_DIR FIT_DIR --sweep-wall S --fit-wall S [--json OUT]
        [--fit-phases ROWS.jsonl [--fit-run NAME]]

SWEEP_DIR is `bioimp sweep sweeps/pouring_14.toml`'s output, FIT_DIR `bioimp fit
fits/pouring.toml`'s; the wall times are each command's own, process start to exit, measured by
the caller in the same run. Both scores are the sweep's: tracking * rmse + effort * effort on the fit's JAX backend,
a configuration failing (inf) where a motor sits at its torque limit in more than
``max_saturation`` of the steps. Prints one JSON object: the published gains' score (the fit's
first start at iteration 0), the sweep's best, the fit's fitted score, the controller-steps each
simulated, and the first point of the fit's loop at which its best loss beat the sweep's best.
With ``--fit-phases`` (the fit run with its progress lines under `scripts/phases.py`, rows of
run NAME) that point is also timed from the fit's process start, and ``target_met`` says
whether it came before the sweep's process ended (the fit reaching the sweep's best score in
less wall time than the sweep).
"""

import argparse
import json
import os

import numpy as np
import pyarrow.parquet as pq

from bioimp.sweep import results


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("sweep")
    ap.add_argument("fit")
    ap.add_argument("--sweep-wall", type=float, required=True)
    ap.add_argument("--fit-wall", type=float, required=True)
    ap.add_argument("--json", default=None)
    ap.add_argument("--fit-phases", default=None)
    ap.add_argument("--fit-run", default=None)
    args = ap.parse_args()

    sweep_meta = json.load(open(os.path.join(args.sweep, "sweep.json")))
    table = results.load(args.sweep)
    best = results.best(table, 1)
    sweep_best = float(best["score"][0].as_py())
    max_sat = sweep_meta["spec"]["score"].get("max_saturation", 0.05)
    n_configs = table.num_rows
    n_steps = sweep_meta.get("n_steps")

    fit = json.load(open(os.path.join(args.fit, "fit.json")))
    table_h = pq.read_table(os.path.join(args.fit, "history.parquet"))
    h = {
        c: table_h.column(c).to_numpy()
        for c in ("iteration", "start", "loss", "frozen", "saturation", "elapsed_s")
    }
    first = (h["iteration"] == 0) & (h["start"] == 0)
    published_score = float(h["loss"][first][0])
    published_saturation = float(h["saturation"][first][0])
    backend = fit.get("backend", "mjx")  # the fit's JAX backend
    fitted = fit["evaluation"]["fitted"][backend]
    fitted_score = (
        float(fitted["loss"])
        if float(fitted["saturation"]) <= max_sat
        else float("inf")
    )
    ok = ~h["frozen"] & (h["saturation"] <= max_sat)
    beat_iteration = beat_s = None
    best_so_far = np.inf
    for it in np.unique(h["iteration"]):
        here = ok & (h["iteration"] == it)
        if here.any():
            best_so_far = min(best_so_far, float(h["loss"][here].min()))
        if best_so_far <= sweep_best:
            beat_iteration = int(it)
            beat_s = float(h["elapsed_s"][h["iteration"] == it].max())
            break
    beat_after_start = None
    if args.fit_phases and beat_iteration is not None:
        # the progress line of that iteration ("NAME: iteration K/N, ..."), K = beat + 1
        mark = f": iteration {beat_iteration + 1}/"
        for line in open(args.fit_phases):
            row = json.loads(line)
            if (
                row.get("run") == args.fit_run
                and row["what"] == "stderr"
                and mark in row["line"]
            ):
                beat_after_start = row["t"]
                break
    fit_steps = fit["config_steps"]
    out = {
        "published_score": published_score,
        "published_saturation": published_saturation,
        "sweep": {
            "backend": sweep_meta.get("backend"),
            "configurations": n_configs,
            "best_score": sweep_best,
            "wall_s": args.sweep_wall,
            "controller_steps": int(n_configs * n_steps) if n_steps else None,
            "steps_per_s_reported": sweep_meta.get("steps_per_s"),
            "wall_s_reported": sweep_meta.get("wall_s"),
        },
        "fit": {
            "backend": backend,
            "gradient": fit["spec"].get("gradient"),
            "starts": fit["spec"]["starts"],
            "iterations": fit["iterations"],
            "fitted_score": fitted_score,
            "fitted_score_c_float64": float(
                fit["evaluation"]["fitted"]["mujoco"]["loss"]
            ),
            "wall_s": args.fit_wall,
            "loop_s": fit["wall_s"],
            "compile_s": fit["compile_s"],
            "controller_steps_of_gradient": fit_steps,
            "config_steps_per_s_after_compile": fit["config_steps_per_s_after_compile"],
            "beat_sweep_at_iteration": beat_iteration,
            "beat_sweep_after_loop_s": beat_s,
            "beat_sweep_after_process_start_s": beat_after_start,
        },
        "fit_wall_over_sweep_wall": args.fit_wall / args.sweep_wall,
        "target_met": None
        if not args.fit_phases
        else bool(beat_after_start is not None and beat_after_start < args.sweep_wall),
        "fit_at_least_as_good": bool(fitted_score <= sweep_best),
        "best_sweep_row": {
            k: float(best[k][0].as_py())
            for k in best.column_names
            if k.startswith(("alpha.", "beta.")) or k in ("rmse", "effort")
        },
        "fitted_values": fit["fitted_values"],
    }
    text = json.dumps(out, indent=2, default=float)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
