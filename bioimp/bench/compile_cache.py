"""The compile rows: time to a first result of two fresh processes on one persistent
compilation cache, cold and then warm (each runs `bioimp.bench.first_result`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from bioimp.bench.row import Row

# run as a child process, so each compile-cache row starts from a fresh interpreter
FIRST_RESULT_MODULE = "bioimp.bench.first_result"


def compile_cache_rows(
    batch: int, steps: int, cache_dir: str, backend: str = "mjx"
) -> list[Row]:
    """Time to a first result of two fresh processes on one persistent cache: cold, then warm.

    Each process runs `bioimp.bench.first_result`; ``start_to_result_s`` counts from its
    launch (interpreter start and imports included) to its first result.

    Args:
      batch: configurations.
      steps: control steps.
      cache_dir: the persistent compilation cache the two processes share (empty at first;
        a folder per backend below it).
      backend: the JAX backend.

    Returns:
      A ``compile-cold`` and a ``compile-warm`` row.

    Raises:
      RuntimeError: a child process failed (its stderr's end in the message).
    """
    argv = [sys.executable, "-m", FIRST_RESULT_MODULE, "--batch", str(batch)]
    cache_dir = os.path.join(cache_dir, backend)
    argv += ["--steps", str(steps), "--cache-dir", cache_dir, "--backend", backend]
    rows = []
    for label in ("cold", "warm"):
        launched = time.time()
        out = subprocess.run(argv, capture_output=True, text=True)
        if out.returncode != 0:
            raise RuntimeError(
                f"{FIRST_RESULT_MODULE} exited with {out.returncode}: {out.stderr[-2000:]}"
            )
        r = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(
            Row.timed(
                backend,
                f"compile-{label}",
                batch,
                steps,
                r["run_s"],
                r["first_call_s"] - r["run_s"],
                start_to_result_s=r["result_at"] - launched,
            )
        )
    return rows
