"""Where a compiled program's device time goes: a JAX profiler trace, summarised by kernel.

`trace` runs a function under `jax.profiler.trace` and returns the Perfetto trace it wrote;
`summarize` reads that trace and answers the questions a latency-bound loop raises: how many
kernels each step launches, how long they run, and how much of the wall time the device is busy
at all (the share of the span from the first kernel's start to the last one's end in which some
kernel runs). A busy fraction far under 1 means the program waits on launches, not on arithmetic
or memory.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import tempfile

import jax

TOP_KERNELS = 30
_COPY_PREFIXES = ("memcpy", "memset")  # stream events that are transfers, not kernels
# XLA:GPU names a fusion's kernel after its kind and root op: loop_add_gather_fusion_1,
# input_scatter_fusion_19, wrapped_transpose_1
_XLA_KERNEL = re.compile(
    r"^(?:loop|input|wrapped)_(?P<root>.+?)(?:_fusion)?(?:[._]\d+)*$"
)


def kernel_kind(name: str) -> str:
    """What a device kernel does, from its name.

    Args:
      name: the kernel's name in the trace.

    Returns:
      ``"copy"`` for memory copies and sets, ``"dynamic-update-slice"`` and ``"scatter"``
      wherever they appear in a fusion (they write in place, one kernel per array), else the
      fusion's root ops (``"add_gather"`` for ``loop_add_gather_fusion_1``) or, for library
      kernels, the name itself.
    """
    lower = name.lower()
    if lower.startswith(_COPY_PREFIXES):
        return "copy"
    if "dynamic_update_slice" in lower:
        return "dynamic-update-slice"
    if "scatter" in lower:
        return "scatter"
    m = _XLA_KERNEL.match(name)
    return m.group("root") if m else name


def trace(fn, args, log_dir: str) -> str:
    """Run ``fn(*args)`` under the profiler, after one call outside it (compile, warm up).

    Args:
      fn: the function, typically `jax.jit`-wrapped.
      args: its positional arguments.
      log_dir: the parent folder; each trace goes to a new folder under it, so traces never
        overwrite each other.

    Returns:
      The path of the Perfetto trace (``perfetto_trace.json.gz``).
    """
    jax.block_until_ready(fn(*args))  # compile, allocate and autotune outside the trace
    os.makedirs(log_dir, exist_ok=True)
    folder = tempfile.mkdtemp(prefix="trace-", dir=log_dir)
    with jax.profiler.trace(folder, create_perfetto_trace=True):
        jax.block_until_ready(fn(*args))
    pattern = os.path.join(folder, "**", "perfetto_trace.json.gz")
    (path,) = glob.glob(pattern, recursive=True)
    return path


def _device_pids(meta) -> dict[int, str]:
    return {
        e["pid"]: e["args"]["name"]
        for e in meta
        if e.get("name") == "process_name" and e["args"]["name"].startswith("/device:")
    }


def _covered(intervals) -> float:
    """Length of the union of (start, end) intervals sorted by start."""
    total, end = 0.0, float("-inf")
    for a, b in intervals:
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def _device_events(events, meta, pids):
    """The device processes' events on their stream lines (all their events if none is named
    so): other lines of a device process (overheads, derived per-op views in some exporters)
    would count the same time twice."""
    on_device = [e for e in events if e.get("ph") == "X" and e.get("pid") in pids]
    streams = {
        (e["pid"], e.get("tid"))
        for e in meta
        if e.get("pid") in pids
        and e.get("name") == "thread_name"
        and e["args"]["name"].startswith("Stream")
    }
    if streams:
        on_device = [e for e in on_device if (e["pid"], e.get("tid")) in streams]
    return on_device


def summarize(path: str, steps: int, top: int = TOP_KERNELS) -> dict:
    """Kernel counts and times on the device streams of a Perfetto trace of ``steps`` steps.

    Args:
      path: a trace from `trace`.
      steps: the control steps the traced program ran (for the per-step figures).
      top: how many kernel names to list.

    Returns:
      A dict with ``kernels`` (launches in all), ``kernels_per_step``, ``kernel_us`` (summed
      kernel time), ``copies`` (memory copies and sets, not counted as kernels), ``span_us``
      (first kernel start to last kernel end), ``busy`` (the share of that span in which some
      kernel runs), ``us_per_step``, ``top``: the ``top`` kernel names by summed time, each
      with count, per-step count, total and mean time; ``kinds``: the same by `kernel_kind`
      (copies included), per step; and ``graphs``: per CUDA graph, see `_graphs`.
      ``processes`` lists every process in the trace; with no device in it (a CPU run) the
      counts are zero and ``devices`` is empty.

    Raises:
      ValueError: ``steps`` is not positive.
    """
    if steps <= 0:
        raise ValueError(f"steps: must be positive, got {steps}")
    with gzip.open(path, "rt") as f:
        events = json.load(f)["traceEvents"]
    meta = [e for e in events if e.get("ph") == "M"]
    pids = _device_pids(meta)
    on_device = _device_events(events, meta, pids)
    kernels = [e for e in on_device if kernel_kind(e["name"]) != "copy"]
    by_name: dict[str, list[float]] = collections.defaultdict(list)
    for e in kernels:
        by_name[e["name"]].append(float(e.get("dur", 0.0)))
    intervals = sorted(
        (float(e["ts"]), float(e["ts"]) + float(e.get("dur", 0.0))) for e in kernels
    )
    span_us = max(b for _, b in intervals) - intervals[0][0] if intervals else 0.0
    ranked = sorted(by_name.items(), key=lambda kv: -sum(kv[1]))[:top]
    by_kind: dict[str, list[float]] = collections.defaultdict(list)
    for e in on_device:
        by_kind[kernel_kind(e["name"])].append(float(e.get("dur", 0.0)))
    return dict(
        processes=sorted(
            {e["args"]["name"] for e in meta if e.get("name") == "process_name"}
        ),
        devices=sorted(set(pids.values())),
        steps=steps,
        kernels=len(kernels),
        kernels_per_step=len(kernels) / steps,
        kernel_us=sum(sum(d) for d in by_name.values()),
        copies=len(on_device) - len(kernels),
        span_us=span_us,
        busy=_covered(intervals) / span_us if span_us else 0.0,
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
        kinds=[
            dict(kind=kind, per_step=len(d) / steps, us_per_step=sum(d) / steps)
            for kind, d in sorted(by_kind.items(), key=lambda kv: -sum(kv[1]))
        ],
        graphs=_graphs(on_device, steps),
    )


def _graphs(on_device, steps: int) -> list[dict]:
    """Per CUDA graph (an XLA command buffer: with XLA's default settings one loop body, or a
    run of kernels, launched as one), heaviest first: launches per step, kernels and copies and
    span per launch, time per step. A launch is one correlation id; events outside graphs are
    left out. Where whole loops are graphs (``--xla_gpu_enable_command_buffer`` with ``WHILE``)
    one launch runs many steps, and ``launches_per_step`` falls below 1 accordingly."""
    launches = collections.defaultdict(lambda: collections.defaultdict(list))
    for e in on_device:
        args = e.get("args") or {}
        if "cuda_graph_id" in args:
            launches[args["cuda_graph_id"]][args.get("correlation_id")].append(e)
    rows = []
    for graph, by_launch in launches.items():
        spans = [
            max(float(e["ts"]) + float(e.get("dur", 0.0)) for e in es)
            - min(float(e["ts"]) for e in es)
            for es in by_launch.values()
        ]
        events = [e for es in by_launch.values() for e in es]
        copies = sum(kernel_kind(e["name"]) == "copy" for e in events)
        rows.append(
            dict(
                graph=str(graph),
                launches_per_step=len(spans) / steps,
                kernels_per_launch=(len(events) - copies) / len(spans),
                copies_per_launch=copies / len(spans),
                span_us_per_launch=sum(spans) / len(spans),
                us_per_step=sum(float(e.get("dur", 0.0)) for e in events) / steps,
            )
        )
    return sorted(rows, key=lambda r: -r["us_per_step"])


def format_summary(s: dict) -> str:
    """A few lines for a terminal: the totals, the heaviest kernels, kinds and graphs.

    Args:
      s: a `summarize` dict.

    Returns:
      The lines, joined by newlines.
    """
    lines = [
        f"{s['kernels']:,} kernels ({s['kernels_per_step']:.1f} per step), "
        f"{s['us_per_step']:.1f} us per step, device busy {s['busy']:.0%}"
    ]
    for k in s["top"][:12]:
        lines.append(
            f"  {k['total_us'] / max(s['kernel_us'], 1e-9):6.1%} {k['per_step']:7.2f}/step "
            f"{k['mean_us']:8.2f} us  {k['name'][:90]}"
        )
    if s.get("kinds"):
        lines.append(
            "by kind: "
            + ", ".join(
                f"{k['kind']} {k['per_step']:.1f}/step {k['us_per_step']:.1f} us/step"
                for k in s["kinds"][:6]
            )
        )
    for g in s.get("graphs", [])[:4]:
        lines.append(
            f"  graph {g['graph']}: {g['launches_per_step']:.2f} launches/step, each "
            f"{g['kernels_per_launch']:.0f} kernels + {g['copies_per_launch']:.0f} copies "
            f"in {g['span_us_per_launch']:.1f} us; {g['us_per_step']:.1f} us/step"
        )
    return "\n".join(lines)
