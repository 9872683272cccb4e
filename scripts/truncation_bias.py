"""How far truncated backpropagation's gradient is from the full one (`SimOptions.truncate_every`).

    python scripts/truncation_bias.py [--steps 2000] [--starts 8] [--windows 1000,500,200,100,50]
                                      [--json OUT]

The problem is `bioimp bench`'s fit problem (the pouring task's 14 per-joint alpha and beta, the
sweep's score), at starts drawn around the published gains. For each window it prints, over the
starts, the cosine between the truncated and the full gradient (in the fit's unconstrained
space) and the ratio of their norms. Cosine 1 and ratio 1 is no bias.
"""

import argparse
import dataclasses
import json

import jax.numpy as jnp
import numpy as np

from bioimp import bench, provenance
from bioimp.fit import bounds


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--starts", type=int, default=8)
    ap.add_argument("--windows", default="1000,500,200,100,50")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    problem, published = bench.fit_problem(args.steps)
    rng = np.random.default_rng(0)
    init = published * np.exp(rng.uniform(-0.5, 0.5, (args.starts, len(published))))
    init = np.clip(
        init, [p.lo for p in problem.fit_params], [p.hi for p in problem.fit_params]
    )
    z = jnp.asarray(bounds.to_z(problem.fit_params, init), jnp.float32)
    full = np.asarray(problem.step(z)[1])
    rows = []
    for window in [int(w) for w in args.windows.split(",")]:
        cut = dataclasses.replace(problem, truncate_every=window)
        got = np.asarray(cut.step(z)[1])
        cosine = np.sum(got * full, 1) / (
            np.linalg.norm(got, axis=1) * np.linalg.norm(full, axis=1)
        )
        ratio = np.linalg.norm(got, axis=1) / np.linalg.norm(full, axis=1)
        row = {
            "steps": args.steps,
            "starts": args.starts,
            "window": window,
            "cosine_median": float(np.median(cosine)),
            "cosine_min": float(np.min(cosine)),
            "norm_ratio_median": float(np.median(ratio)),
        }
        print(json.dumps(row), flush=True)
        rows.append(row)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"environment": provenance.environment(), "results": rows}, f, indent=2
            )


if __name__ == "__main__":
    main()
