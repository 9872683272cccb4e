"""Where a compiled program's device time goes: a JAX profiler trace, summarised by kernel.

`trace` runs a function under `jax.profiler.trace` and returns the Perfetto trace it wrote;
`summarize` reads that trace and answers the questions a latency-bound loop raises: how many
kernels each step launches, how long they run, and how much of the wall time the device is busy
at all (kernel time over the span from the first kernel's start to the last one's end). A busy
fraction far under 1 means the program waits on launches, not on arithmetic or memory.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os

import jax

TOP_KERNELS = 30


def trace(fn, args, log_dir: str) -> str:
    """Run ``fn(*args)`` (compiled and warmed up first) under the profiler; the trace's path."""
    jax.block_until_ready(fn(*args))  # compile, allocate and autotune outside the trace
    before = set(
        glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    )
    with jax.profiler.trace(log_dir, create_perfetto_trace=True):
        jax.block_until_ready(fn(*args))
    after = set(
        glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    )
    (path,) = after - before
    return path


def _device_pids(meta) -> dict[int, str]:
    return {
        e["pid"]: e["args"]["name"]
        for e in meta
        if e.get("name") == "process_name" and e["args"]["name"].startswith("/device:")
    }


def summarize(path: str, steps: int, top: int = TOP_KERNELS) -> dict:
    """Kernel counts and times on the device streams of a Perfetto trace of ``steps`` steps.

    Returns a dict with ``kernels`` (launches in all), ``kernels_per_step``, ``kernel_us``
    (summed kernel time), ``span_us`` (first kernel start to last kernel end), ``busy`` (their
    ratio; kernels on concurrent streams can push it over 1), ``us_per_step`` and ``top``: the
    ``top`` kernel names by summed time, each with count, per-step count, total and mean time.
    With no device in the trace (a CPU run) the counts are zero and ``devices`` is empty.
    """
    with gzip.open(path, "rt") as f:
        events = json.load(f)["traceEvents"]
    meta = [e for e in events if e.get("ph") == "M"]
    pids = _device_pids(meta)
    kernels = [e for e in events if e.get("ph") == "X" and e.get("pid") in pids]
    by_name: dict[str, list[float]] = collections.defaultdict(list)
    for e in kernels:
        by_name[e["name"]].append(float(e.get("dur", 0.0)))
    kernel_us = sum(sum(d) for d in by_name.values())
    if kernels:
        start = min(float(e["ts"]) for e in kernels)
        end = max(float(e["ts"]) + float(e.get("dur", 0.0)) for e in kernels)
        span_us = end - start
    else:
        span_us = 0.0
    ranked = sorted(by_name.items(), key=lambda kv: -sum(kv[1]))[:top]
    return dict(
        processes=sorted(
            {e["args"]["name"] for e in meta if e.get("name") == "process_name"}
        ),
        devices=sorted(set(pids.values())),
        steps=steps,
        kernels=len(kernels),
        kernels_per_step=len(kernels) / steps,
        kernel_us=kernel_us,
        span_us=span_us,
        busy=kernel_us / span_us if span_us else 0.0,
        us_per_step=span_us / steps,
        top=[
            dict(
                name=name,
                count=len(d),
                per_step=len(d) / steps,
                total_us=sum(d),
                mean_us=sum(d) / len(d),
            )
            for name, d in ranked
        ],
    )


def format_summary(s: dict) -> str:
    """A few lines for a terminal: the totals, then the heaviest kernels."""
    lines = [
        f"{s['kernels']:,} kernels ({s['kernels_per_step']:.1f} per step), "
        f"{s['us_per_step']:.1f} us per step, device busy {s['busy']:.0%}"
    ]
    for k in s["top"][:12]:
        lines.append(
            f"  {k['total_us'] / max(s['kernel_us'], 1e-9):6.1%} {k['per_step']:7.2f}/step "
            f"{k['mean_us']:8.2f} us  {k['name'][:90]}"
        )
    return "\n".join(lines)
