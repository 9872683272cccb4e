"""Operation counts of the compiled gradient program, per `simulate` option set (XLA:CPU).

    python scripts/hlo_counts.py '[{"checkpoint_every": 10}, {"checkpoint_every": 1}]' \\
        --batch 16 --steps 2000 --json out.json

The counts (dynamic-update-slices, copies, fusions, gathers, loops) come from the optimised HLO
text of `jax.grad` of the benchmark loss (`bioimp.bench.gradient_fn`), with XLA's temporary
memory per configuration-step and the compile time: how a reverse-mode layout or an MJX option
(e.g. ``{"static_indexing": "gathers"}``) changes the program, on a machine without a GPU.
XLA:GPU fuses differently, so these are proxies for kernel counts, not kernel counts.
"""

from __future__ import annotations

import argparse
import json
import re
import time

from bioimp import bench, provenance  # bioimp sets the XLA:CPU flags before jax starts

OPS = ("dynamic-update-slice", "copy", "fusion", "gather", "scatter", "while")


def counts(options: dict, batch: int, steps: int) -> dict:
    """Operation counts, memory and compile time of the gradient program with ``options``."""
    model, params, gains = bench.workload(batch)
    fn = bench.gradient_fn(model, params, steps, **options)
    t0 = time.perf_counter()
    compiled = fn.lower(gains).compile()
    compile_s = time.perf_counter() - t0
    text = compiled.as_text()
    ops = re.findall(r"= \S+ ([a-z\-]+)\(", text)
    # loops have tuple shapes (with spaces); on the CPU each scatter is one such loop
    ops += ["while"] * len(re.findall(r"\) while\(", text))
    return dict(
        options=options,
        compile_s=compile_s,
        bytes_per_config_step=bench.compiled_memory(compiled).get("temp_bytes", 0)
        / (batch * steps),
        ops={op: ops.count(op) for op in OPS},
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("variants", help="JSON list of simulate options")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args(argv)
    rows = []
    for options in bench.check_variants(json.loads(args.variants), args.steps):
        rows.append(counts(options, args.batch, args.steps))
        r = rows[-1]
        print(
            f"{r['options']}: compile {r['compile_s']:.1f} s, "
            f"{r['bytes_per_config_step']:.1f} B/config-step, {r['ops']}",
            flush=True,
        )
    if args.json:
        env = provenance.environment()
        provenance.write_json(
            args.json,
            dict(environment=env, batch=args.batch, steps=args.steps, rows=rows),
        )


if __name__ == "__main__":
    main()
