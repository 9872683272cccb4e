"""Where a compiled program's device time goes: a JAX profiler trace, summarised by kernel.

`trace` runs a function under `jax.profiler.trace` and returns the Perfetto trace it wrote;
`summarize` reads that trace and answers the questions a latency-bound loop raises: how many
kernels each step launches, how long they run, and how much of the wall time the device is busy
at all (the share of the span from the first kernel's start to the last one's end in which some
kernel runs). A busy fraction far under 1 means the program waits on launches, not on arithmetic
or memory.

`step_cost` and `copy_bandwidth` answer the other question: whether a step that keeps the device
busy is bound by memory traffic. `step_cost` is XLA's own count of the bytes one step's kernels
read and write (and its flops); `copy_bandwidth` the rate at which this device copies memory.
Their ratio, set beside a trace's time per step, says how far the step is from the card's
bandwidth.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import math
import os
import re
import tempfile
import time

import jax
import jax.numpy as jnp

TOP_KERNELS = 30
COPY_BYTES = 1 << 28  # the array `copy_bandwidth` streams: 256 MiB, far above any cache
COPY_REPS = 10
HLO_FILE = "program.hlo.txt.gz"  # a profiled program's optimised HLO, beside its trace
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
      fn: the function, typically `jax.jit`-wrapped or compiled (`jax.stages.Compiled`).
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


_DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "bf16": 2, "f16": 2, "s16": 2, "u16": 2}
_DTYPE_BYTES.update({"f32": 4, "s32": 4, "u32": 4, "f64": 8, "s64": 8, "u64": 8})
_SHAPE = re.compile(r"\b(" + "|".join(_DTYPE_BYTES) + r")\[([\d,]*)\]")
_INSTRUCTION = re.compile(
    r"^\s*(?:ROOT )?%(?P<name>[\w.\-]+) = (?P<out>.*?) (?P<op>[a-z][\w\-]*)\((?P<rest>.*)$"
)
# the optimised program's top-level kernels
_KERNEL_OPS = ("fusion", "custom-call", "copy")


def _shape_bytes(text: str) -> list[int]:
    return [
        _DTYPE_BYTES[dtype] * math.prod(int(d) for d in dims.split(",") if d)
        for dtype, dims in _SHAPE.findall(text)
    ]


def _stage(op_name: str) -> str:
    """The part of the step an op belongs to, from its JAX name: the first scope inside the
    loop body (``fwd_position``, ``fwd_velocity``, ...; a JAX function name such as
    ``jit(_take)`` names no stage), ``"step"`` for an op directly in the body (the law, the
    DMP, the metrics), ``"outside"`` for one outside the loop."""
    for marker in ("checkpoint/", "while/body/"):
        if marker in op_name:
            rest = op_name.rsplit(marker, 1)[1].removeprefix("closed_call/")
            head, sep, _ = rest.partition("/")
            return head if sep and not head.startswith(("jit(", "vmap(")) else "step"
    return "outside"


def kernels_of(hlo: str) -> dict[str, dict]:
    """Each kernel of a compiled program: the bytes it reads and writes, and where it comes
    from, from the program's optimised HLO text.

    A kernel is a top-level fusion, custom call or copy; its bytes are its operands' and its
    result's. A fusion that updates a buffer in place (a dynamic-update-slice or scatter)
    moves only its other operands, read and then written, not the buffer. Names are keyed as
    XLA:GPU names the kernels in a trace (``loop_add_fusion.1`` runs as ``loop_add_fusion_1``).

    Args:
      hlo: ``jax.jit(f).lower(...).compile().as_text()``.

    Returns:
      Kernel name to ``{"bytes": per launch, "op": its JAX op name, "stage": `_stage`}``.
    """
    out = {}
    for line in hlo.splitlines():
        m = _INSTRUCTION.match(line)
        if not m or m["op"] not in _KERNEL_OPS:
            continue
        operands = re.split(r"\),\s+[a-z_]+=", m["rest"], maxsplit=1)[0]
        ins = _shape_bytes(operands)
        name = re.sub(r"\W", "_", m["name"])
        if kernel_kind(name) in ("dynamic-update-slice", "scatter") and ins:
            moved = 2.0 * (sum(ins) - max(ins))
        else:
            moved = float(sum(ins) + sum(_shape_bytes(m["out"])))
        op = re.search(r'op_name="([^"]*)"', m["rest"])
        op = op.group(1) if op else ""
        out[name] = dict(bytes=moved, op=op, stage=_stage(op))
    return out


_COMPUTATION = re.compile(r"^(?:ENTRY )?%(?P<name>[\w.\-]+) .*\{\s*$")
# instructions that launch nothing: they name, group or reinterpret buffers
_FREE_OPS = ("parameter", "get-tuple-element", "tuple", "constant", "bitcast")


def _computations(hlo: str) -> tuple[dict, str | None]:
    """The HLO text's computations, name -> [(op, rest of the line)], and the entry's name."""
    comps, entry, current = {}, None, None
    for line in hlo.splitlines():
        head = _COMPUTATION.match(line)
        if head:
            current = head["name"]
            comps[current] = []
            if line.startswith("ENTRY"):
                entry = current
            continue
        if line.startswith("}"):
            current = None
            continue
        m = _INSTRUCTION.match(line)
        if m and current is not None:
            comps[current].append((m["op"], m["rest"]))
    return comps, entry


def _called(rest: str, *keys: str) -> list[str]:
    """The computations an instruction names under ``keys`` (``body=%b``, ``to_apply=%f``,
    ``branch_computations={%t, %f}``)."""
    names = []
    for key in keys:
        m = re.search(key + r"=(\{[^}]*\}|%?[\w.\-]+)", rest)
        if m:
            names += [n.lstrip("%") for n in re.findall(r"%?[\w.\-]+", m.group(1))]
    return names


def loop_kernels(hlo: str, steps: int | None = None) -> dict:
    """Kernels per iteration of the compiled program's loops, from its optimised HLO text.

    A kernel is an instruction of a loop body that launches work: a fusion, a custom call, a
    copy, or an unfused op (XLA:CPU leaves many ops unfused), not a parameter, tuple or
    bitcast. A loop nested in a body counts its own body's kernels once (its trip count is
    not in the text) and is counted under ``nested_loops``; a conditional counts its largest
    branch.

    Args:
      hlo: ``jax.jit(f).lower(...).compile().as_text()``.
      steps: the run's control steps: only the loops that XLA knows run this many times are
        the step's (XLA hoists small loops out of the step, to run once); None for all.

    Returns:
      ``{"loops": [{"body", "trips", "kernels", "nested_loops"}, ...]`` (the outermost while
      loops in program order: a run's scan, and under `jax.grad` its forward and backward
      sweeps; ``trips`` XLA's known trip count or None), ``"kernels_per_step"`` (the sum over
      the step's loops: one iteration of each per control step)}.
    """
    comps, entry = _computations(hlo)

    def count(name: str, seen: tuple) -> tuple[int, int]:
        kernels = nested = 0
        for op, rest in comps.get(name, ()):
            if op == "while":
                for body in _called(rest, "body"):
                    if body not in seen:
                        k, m = count(body, seen + (body,))
                        kernels, nested = kernels + k, nested + 1 + m
            elif op == "conditional":
                branches = _called(
                    rest, "branch_computations", "true_computation", "false_computation"
                )
                sizes = [count(b, seen + (b,)) for b in branches if b not in seen]
                if sizes:
                    k, m = max(sizes)
                    kernels, nested = kernels + k + 1, nested + m
            elif op == "call":
                for callee in _called(rest, "to_apply"):
                    k, m = count(callee, seen + (callee,))
                    kernels, nested = kernels + k, nested + m
            elif op not in _FREE_OPS:
                kernels += 1
        return kernels, nested

    loops = []

    def outer(name: str, seen: tuple) -> None:
        for op, rest in comps.get(name, ()):
            if op == "while":
                trips = re.search(r'"known_trip_count":\{"n":"(\d+)"\}', rest)
                trips = int(trips.group(1)) if trips else None
                for body in _called(rest, "body"):
                    k, m = count(body, seen + (body,))
                    loops.append(
                        {"body": body, "trips": trips, "kernels": k, "nested_loops": m}
                    )
            elif op == "call":
                for callee in _called(rest, "to_apply"):
                    if callee not in seen:
                        outer(callee, seen + (callee,))

    if entry is not None:
        outer(entry, (entry,))
    per_step = sum(
        x["kernels"] for x in loops if steps is None or x["trips"] in (steps, None)
    )
    return {"loops": loops, "kernels_per_step": per_step}


def _cost(compiled) -> dict:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jax: one dict per module
        cost = cost[0]
    return {k: float(cost.get(k, 0.0)) for k in ("flops", "bytes accessed")}


def step_cost(make, args) -> dict:
    """XLA's cost analysis of one step of a compiled loop: bytes read and written, and flops.

    XLA's cost analysis counts a loop's body once, whatever its trip count, so the whole
    program's figure is one step plus the code outside the loop. One step alone is the
    difference between the program with its loop unrolled twice and the same program as it is:
    the unrolled body holds two steps, the code outside it is the same. Bytes are those of the
    compiled kernels' operands and results (XLA counts an in-place update by what it writes),
    i.e. the step's traffic to device memory, caches aside. Where XLA fuses kernels across the
    boundary of the two unrolled steps, which the rolled loop cannot, the difference falls below
    a step of the loop as it runs; the whole program's bytes (one step plus the code outside
    the loop) bound it from above, so the two figures bracket the step.

    Args:
      make: ``make(unroll=u)`` returns the `jax.jit`-wrapped program with its steps unrolled
        ``u`` at a time (`bioimp.simulate`'s ``unroll``).
      args: the program's positional arguments (shapes matter, values do not).

    Returns:
      ``{"bytes_per_step", "flops_per_step", "program_bytes"}``: one step's bytes and flops for
      the whole batch, and the bytes of the program as it runs (the upper bound).
    """
    one, two = (_cost(make(unroll=u).lower(*args).compile()) for u in (1, 2))
    return dict(
        bytes_per_step=two["bytes accessed"] - one["bytes accessed"],
        flops_per_step=two["flops"] - one["flops"],
        program_bytes=one["bytes accessed"],
    )


def copy_bandwidth(n_bytes: int = COPY_BYTES, reps: int = COPY_REPS) -> float:
    """This device's memory bandwidth as an elementwise pass over a large float32 array
    measures it: bytes read plus bytes written per second, the best of ``reps`` passes.

    Args:
      n_bytes: the array's size.
      reps: timed passes (after one that compiles).

    Returns:
      Bytes per second.
    """
    x = jnp.ones(n_bytes // 4, jnp.float32)
    double = jax.jit(lambda a: a * 2.0)
    jax.block_until_ready(double(x))
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(double(x))
        best = min(best, time.perf_counter() - t0)
    return 2 * x.nbytes / best


def traffic(cost: dict, us_per_step: float, bandwidth: float, batch: int) -> dict:
    """A step's memory traffic (`step_cost`) against its time and the device's bandwidth.

    Args:
      cost: a `step_cost` dict.
      us_per_step: the step's time on the device (`summarize`'s ``us_per_step``; 0 where the
        trace has no device).
      bandwidth: the device's bytes per second (`copy_bandwidth`).
      batch: configurations per step.

    Returns:
      ``cost`` with ``bytes_per_configuration_step``, ``flops_per_configuration_step``,
      ``bandwidth``, and where the step's time is known ``achieved`` (bytes per second) and
      ``share`` (``achieved / bandwidth``: near 1 means the step is bound by memory traffic).
    """
    out = dict(
        cost,
        bytes_per_configuration_step=cost["bytes_per_step"] / batch,
        flops_per_configuration_step=cost["flops_per_step"] / batch,
        bandwidth=bandwidth,
    )
    if us_per_step > 0:
        out["achieved"] = cost["bytes_per_step"] / (us_per_step * 1e-6)
        out["share"] = out["achieved"] / bandwidth
    return out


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


def summarize(
    path: str, steps: int, top: int = TOP_KERNELS, hlo: str | None = None
) -> dict:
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
      counts are zero and ``devices`` is empty. With ``hlo`` (the program's optimised HLO
      text) each ``top`` kernel also has its ``bytes`` per launch, ``op`` and ``stage``
      (`kernels_of`) and ``bytes_per_s`` while it runs, and ``hlo`` sums them:
      ``bytes_per_step`` over the kernels found in the HLO, ``bytes_per_s`` over their time,
      ``found`` the share of the kernel time they take, ``stages`` kernels, time and bytes per
      step by stage.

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
    summary = dict(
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
    if hlo is not None:
        known = kernels_of(hlo)
        for k in summary["top"]:
            if k["name"] in known:
                k.update(known[k["name"]])
                k["bytes_per_s"] = (
                    k["bytes"] * k["count"] / (k["total_us"] * 1e-6 or 1e-30)
                )
        found = {n: d for n, d in by_name.items() if n in known}
        found_us = sum(sum(d) for d in found.values())
        moved = sum(known[n]["bytes"] * len(d) for n, d in found.items())
        stages = collections.defaultdict(lambda: [0, 0.0, 0.0])  # launches, us, bytes
        for n, d in found.items():
            st = stages[known[n]["stage"]]
            st[0] += len(d)
            st[1] += sum(d)
            st[2] += known[n]["bytes"] * len(d)
        summary["hlo"] = dict(
            bytes_per_step=moved / steps,
            bytes_per_s=moved / (found_us * 1e-6) if found_us else 0.0,
            found=found_us / summary["kernel_us"] if summary["kernel_us"] else 0.0,
            stages=[
                dict(
                    stage=name,
                    kernels_per_step=n / steps,
                    us_per_step=us / steps,
                    bytes_per_step=b / steps,
                )
                for name, (n, us, b) in sorted(stages.items(), key=lambda kv: -kv[1][1])
            ],
        )
    return summary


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
        rate = f" {k['bytes_per_s'] / 1e12:5.2f} TB/s" if "bytes_per_s" in k else ""
        lines.append(
            f"  {k['total_us'] / max(s['kernel_us'], 1e-9):6.1%} {k['per_step']:7.2f}/step "
            f"{k['mean_us']:8.2f} us{rate}  {k['name'][:90]}"
        )
    if "hlo" in s:
        h = s["hlo"]
        lines.append(
            f"kernels by the HLO's shapes: {h['bytes_per_step'] / 1e6:.1f} MB per step, "
            f"{h['bytes_per_s'] / 1e12:.2f} TB/s while they run ({h['found']:.0%} of kernel "
            "time found in the HLO)"
        )
        lines.append(
            "by stage: "
            + ", ".join(
                f"{st['stage']} {st['kernels_per_step']:.1f}/step {st['us_per_step']:.1f} us "
                f"{st['bytes_per_step'] / 1e6:.1f} MB"
                for st in h["stages"][:6]
            )
        )
    if s.get("kinds"):
        lines.append(
            "by kind: "
            + ", ".join(
                f"{k['kind']} {k['per_step']:.1f}/step {k['us_per_step']:.1f} us/step"
                for k in s["kinds"][:6]
            )
        )
    if "traffic" in s:
        t = s["traffic"]
        line = (
            f"traffic (XLA's count): {t['bytes_per_configuration_step'] / 1e3:.1f} kB and "
            f"{t['flops_per_configuration_step'] / 1e3:.1f} kflop per configuration-step, "
            f"{t['bytes_per_step'] / 1e6:.1f} MB per step"
        )
        if "share" in t:
            line += (
                f"; {t['achieved'] / 1e12:.2f} TB/s, {t['share']:.0%} of the "
                f"{t['bandwidth'] / 1e12:.2f} TB/s this device copies at"
            )
        lines.append(line)
    for g in s.get("graphs", [])[:4]:
        lines.append(
            f"  graph {g['graph']}: {g['launches_per_step']:.2f} launches/step, each "
            f"{g['kernels_per_launch']:.0f} kernels + {g['copies_per_launch']:.0f} copies "
            f"in {g['span_us_per_launch']:.1f} us; {g['us_per_step']:.1f} us/step"
        )
    return "\n".join(lines)
