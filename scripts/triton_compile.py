"""How long Triton takes to compile the chain backend's kernels for a GPU, on any host: the
pouring fit's kernels (its step in forward or reverse mode, 8 starts x 10,000 steps) lowered to
Triton IR for CUDA, then compiled by the ``triton`` package for sm_90 with its passes timed.

    python scripts/triton_compile.py dump DIR [--gradient forward] [--starts 8]
    .../triton-venv/bin/python scripts/triton_compile.py compile DIR [--ptxas PATH]

``dump`` runs in the project's environment (no GPU needed) and writes each kernel's Triton IR to
``DIR/<kernel>.ttir``: the step's (the tangent kernel in forward mode: a program a start up to
32 starts, a program a block of 32 above; the reverse kernels in reverse mode) and the forward
kernel's. ``compile`` runs where ``pip install triton`` went (it needs neither jax
nor bioimp): per kernel, ``triton.compile``'s wall time and the slowest passes of its ttgir
stage (``MLIR_ENABLE_TIMING``), and with ``--ptxas`` (a ptxas that reads Triton's PTX) the
registers and spills, and (with the ``nvdisasm`` beside it) the steps' loop's size in SASS
instructions: one warp runs a step's instructions in sequence, so a fit's time per step
follows the loop's length. This measures private code, the kernels of `bioimp.sim._chain_kernel`,
lowered as tests/test_chain_kernel.py lowers them (``interpret=False`` on a CPU host).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time


def dump(folder: str, gradient: str, starts: int, steps: int) -> None:
    import jax
    import jax.numpy as jnp
    from jax._src.pallas.triton import pallas_call_registration as registration

    from bioimp.bench import fitting
    from bioimp.fit import problem as fit_problem
    from bioimp.sim import _chain_kernel

    os.makedirs(folder, exist_ok=True)
    lower = registration.lowering.lower_jaxpr_to_triton_module

    def keep(*args, **kwargs):
        out = lower(*args, **kwargs)
        text = out.module.operation.get_asm(enable_debug_info=False)
        name = re.search(r"tt.func public @(\w+)", text).group(1)
        with open(os.path.join(folder, f"{name}.ttir"), "w") as f:
            f.write(text)
        print(f"{name}: {text.count(chr(10))} lines of Triton IR")
        return out

    registration.lowering.lower_jaxpr_to_triton_module = keep
    batched = _chain_kernel.batched
    _chain_kernel.batched = lambda *a, interpret: batched(*a, interpret=False)
    kernel = "pallas-jvp" if gradient == "forward" else "pallas"
    fit_problem._kernel = lambda problem: kernel
    problem, published = fitting.fit_problem(steps, gradient, "chain")
    z = jnp.zeros((starts, len(published)), jnp.float32)
    triton_call = jax.export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")
    export = lambda fn: jax.export.export(
        jax.jit(fn), platforms=["cuda"], disabled_checks=[triton_call]
    )(z)
    export(fit_problem._setup(problem))  # the step: the tangent or the reverse kernels
    losses = fit_problem._per_start_losses(problem)
    export(
        lambda z: losses(z)[0]
    )  # the values alone: the forward kernel, as a sweep runs


def compile_all(folder: str, ptxas: str | None) -> None:
    os.environ["MLIR_ENABLE_TIMING"] = "1"
    os.environ.setdefault("TRITON_DEFAULT_FP_FUSION", "1")
    kernels = [f for f in os.listdir(folder) if f.endswith(".ttir")]
    for name in sorted(f for f in kernels if os.path.isfile(os.path.join(folder, f))):
        cache = os.path.join(folder, "cache-" + name)  # empty: Triton compiles afresh
        shutil.rmtree(cache, ignore_errors=True)
        os.environ["TRITON_CACHE_DIR"] = cache
        code = (
            "import sys, time, triton\n"
            "from triton.backends.compiler import GPUTarget\n"
            "t = time.perf_counter()\n"
            "k = triton.compile(sys.argv[1], target=GPUTarget('cuda', 90, 32),"
            " options={'num_warps': 1, 'num_stages': 1})\n"
            "print('WALL', time.perf_counter() - t)\n"
            "open(sys.argv[1] + '.ptx', 'w').write(k.asm['ptx'])\n"
        )
        path = os.path.join(folder, name)
        run = subprocess.run(
            [sys.executable, "-c", code, path], capture_output=True, text=True
        )
        text = run.stdout + run.stderr
        wall = float(re.search(r"WALL ([0-9.]+)", text).group(1))
        passes = re.findall(r"^\s+([0-9.]+) \(\s*[0-9.]+%\)\s+(\w+)$", text, re.M)
        row = {
            "kernel": name[:-5],
            "triton_compile_s": round(wall, 2),
            "ttgir_total_s": float(
                re.search(r"Total Execution Time: ([0-9.]+)", text).group(1)
            ),
            "slowest_passes_s": {
                p: float(s)
                for s, p in sorted(passes, key=lambda x: -float(x[0]))[:3]
                if p != "Total"
            },
        }
        if ptxas:
            t = time.perf_counter()
            out = subprocess.run(
                [ptxas, "-v", "-arch=sm_90a", path + ".ptx", "-o", path + ".cubin"],
                capture_output=True,
                text=True,
            ).stderr
            row["ptxas_s"] = round(time.perf_counter() - t, 2)
            regs = re.search(r"Used (\d+) registers", out)
            spills = re.search(r"(\d+) bytes spill stores", out)
            row["registers"] = int(regs.group(1)) if regs else None
            row["spill_store_bytes"] = int(spills.group(1)) if spills else None
            nvdisasm = os.path.join(os.path.dirname(ptxas), "nvdisasm")
            if os.path.exists(nvdisasm):
                sass = subprocess.run(
                    [nvdisasm, "-c", path + ".cubin"], capture_output=True, text=True
                ).stdout
                row["loop_instructions"] = _loop_instructions(sass)
                row["loop_kib"] = round(row["loop_instructions"] * 16 / 1024, 1)
        print(json.dumps(row))


def _loop_instructions(sass: str) -> int:
    """The SASS instructions (16 bytes each on sm_90) of the kernel's longest loop, the steps'
    loop: from the label of the backward branch spanning most code to that branch."""
    lines = sass.splitlines()
    labels = {
        m.group(1): i
        for i, line in enumerate(lines)
        if (m := re.match(r"^\.(\w+):", line))
    }
    spans = [
        (labels[m.group(1)], i)
        for i, line in enumerate(lines)
        if (m := re.search(r"BRA `\(\.(\w+)\)", line)) and labels.get(m.group(1), i) < i
    ]
    start, end = max(spans, key=lambda span: span[1] - span[0])
    return sum(
        1 for line in lines[start : end + 1] if re.match(r"^\s+/\*[0-9a-f]+\*/", line)
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("dump", "compile"))
    p.add_argument("folder")
    p.add_argument("--gradient", default="forward", choices=("forward", "reverse"))
    p.add_argument("--starts", type=int, default=8)
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--ptxas", default=None)
    a = p.parse_args()
    if a.what == "dump":
        dump(a.folder, a.gradient, a.starts, a.steps)
    else:
        compile_all(a.folder, a.ptxas)


if __name__ == "__main__":
    main()
