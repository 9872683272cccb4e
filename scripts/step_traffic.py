"""XLA's count of one MJX step's memory traffic and flops, forward and gradient, per
configuration-step (`bioimp.bench.profiling.step_cost`), for this tree's bioimp or another's.

    python scripts/step_traffic.py --batch 64 [--bioimp DIR] [--json out.json]

``--bioimp DIR`` imports the bioimp package under DIR instead (an earlier revision:
``git archive REV bioimp | tar -x -C DIR``), so two revisions' programs compare on one machine.
The counts are those of this machine's XLA backend: XLA:CPU fuses differently from XLA:GPU.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument(
        "--steps", type=int, default=100, help="loop length (the count is per step)"
    )
    p.add_argument("--modes", default="forward,gradient")
    p.add_argument("--bioimp", help="a folder holding the bioimp package to measure")
    p.add_argument("--json")
    args = p.parse_args()
    if args.bioimp:
        sys.path.insert(0, os.path.abspath(args.bioimp))
    import bioimp
    from bioimp.bench import _workload, profiling

    model, params = _workload.reference()
    gains = _workload.gains(model.nu, args.batch)
    rows = []
    for mode in args.modes.split(","):
        make = {"forward": _workload.forward_fn, "gradient": _workload.gradient_fn}[
            mode
        ]
        cost = profiling.step_cost(
            lambda unroll, make=make: make(model, params, args.steps, unroll=unroll),
            (gains,),
        )
        row = dict(
            mode=mode,
            batch=args.batch,
            bioimp=os.path.dirname(os.path.dirname(bioimp.__file__)),
            bytes_per_configuration_step=cost["bytes_per_step"] / args.batch,
            flops_per_configuration_step=cost["flops_per_step"] / args.batch,
        )
        print(
            f"{mode:9s} {row['bytes_per_configuration_step'] / 1e3:8.1f} kB "
            f"{row['flops_per_configuration_step'] / 1e3:8.1f} kflop per configuration-step",
            flush=True,
        )
        rows.append(row)
    if args.json:
        from bioimp import provenance

        with open(args.json, "w") as f:
            json.dump(
                {"environment": provenance.environment(), "results": rows}, f, indent=1
            )


if __name__ == "__main__":
    main()
