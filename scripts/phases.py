"""Where a bioimp command's wall time goes, from the interpreter's start: a command of the CLI
run in this process, with every line it writes to stderr, every JAX compile event (tracing,
lowering, the backend's compile, the persistent cache's lookups) and the imports and the JAX
backend's start stamped with the seconds since the process began.

    python scripts/phases.py OUT.jsonl [--profile FILE.pstats] -- fit fits/pouring.toml --out D

One JSON row per event appended to OUT.jsonl (``{"t": seconds since the process started,
"what": ..., ...}``, with ``"run": $RUN_NAME`` where that is set) and printed as it lands; the last row is the command's exit. With
``--profile`` the whole command runs under cProfile and the statistics go to FILE (the top
functions by cumulative time are printed too); the profiler slows Python-heavy stages such as
tracing, so the phases of a profiled run are not the command's own.
"""

from __future__ import annotations

import json
import os
import sys
import time


def _process_start() -> float:
    """The process's start as a ``time.time()`` value (Linux: /proc), else now."""
    try:
        with open("/proc/self/stat") as f:
            ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return time.time() - (uptime - ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return time.time()


START = _process_start()


def main() -> int:
    argv = sys.argv[1:]
    if "--" not in argv:
        sys.exit(__doc__)
    cut = argv.index("--")
    own, command = argv[:cut], argv[cut + 1 :]
    out = own[0]
    profile = own[own.index("--profile") + 1] if "--profile" in own else None
    rows = open(out, "a")
    run = os.environ.get(
        "RUN_NAME"
    )  # a name for this run's rows, where several share a file

    def row(what, **fields):
        r = {"t": round(time.time() - START, 4), "what": what, **fields}
        if run:
            r["run"] = run
        rows.write(json.dumps(r) + "\n")
        rows.flush()
        print(json.dumps(r), file=sys.__stdout__, flush=True)

    row("python ready", command=command)

    class Stamped:
        def __init__(self, stream):
            self.stream, self.buffer = stream, ""

        def write(self, text):
            self.stream.write(text)
            self.buffer += text
            *lines, self.buffer = self.buffer.split("\n")
            for line in lines:
                if line.strip():
                    row("stderr", line=line[:300])
            return len(text)

        def flush(self):
            self.stream.flush()

        def __getattr__(self, name):
            return getattr(self.stream, name)

    sys.stderr = Stamped(sys.stderr)
    import bioimp.cli  # noqa: E402  (the import is a phase)

    row("bioimp.cli imported")
    import jax

    row("jax imported")

    def on_event(name, secs, **kw):
        row(
            "jax event",
            event=name,
            secs=round(secs, 4),
            **{k: str(v) for k, v in kw.items()},
        )

    jax.monitoring.register_event_duration_secs_listener(on_event)
    t = time.time()
    devices = jax.devices()
    row("jax backend started", secs=round(time.time() - t, 4), devices=str(devices))
    code = 0
    try:
        if profile:
            import cProfile
            import pstats

            pr = cProfile.Profile()
            try:
                pr.runcall(bioimp.cli.main, command)
            finally:
                pr.dump_stats(profile)
                pstats.Stats(pr, stream=sys.__stdout__).sort_stats(
                    "cumtime"
                ).print_stats(40)
        else:
            bioimp.cli.main(command)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    row("exit", code=code)
    return code


if __name__ == "__main__":
    sys.exit(main())
