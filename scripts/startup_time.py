"""Wall time of the commands that compute nothing (``bioimp --help``, ``bioimp tasks``, a
sub-command's help), each from a fresh interpreter, median of several runs:

    python scripts/startup_time.py [--runs 7] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

COMMANDS = (["--help"], ["tasks"], ["sweep", "--help"], ["--version"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--json", help="also write the rows here")
    args = parser.parse_args()
    rows = []
    for argv in COMMANDS:
        times = []
        for _ in range(args.runs):
            t0 = time.perf_counter()
            subprocess.run(
                [sys.executable, "-m", "bioimp.cli", *argv],
                check=True,
                stdout=subprocess.DEVNULL,
            )
            times.append(time.perf_counter() - t0)
        row = {
            "command": "bioimp " + " ".join(argv),
            "median_s": statistics.median(times),
        }
        rows.append(row)
        print(f"{row['command']:<22} {row['median_s']:.3f} s (median of {args.runs})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
