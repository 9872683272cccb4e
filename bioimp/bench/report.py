"""Benchmark results as text and files: the quick table, one line per row, markdown, JSON.

A result is `bioimp.bench.run`'s or `bioimp.bench.suite`'s dict: ``environment`` (from
`bioimp.provenance`) and ``results``, one row each (`bioimp.bench.row.Row.as_dict`).
"""

from __future__ import annotations

import json

from bioimp import provenance
from bioimp.bench import profiling


def _device_line(env: dict, mjx: bool = False) -> str:
    v = env["versions"]
    line = (
        f"device: {env['device']} ({env['jax_backend']}), {env['cpu_count']} CPUs, "
        f"jax {v['jax']}, mujoco {v['mujoco']}"
    )
    return line + (f", mjx {v['mujoco-mjx']}" if mjx else "")


def _options(row: dict, sep: str = ",") -> str:
    """A row's simulate options, and its rate over MuJoCo's rollout where measured."""
    items = [f"{k}={v}" for k, v in (row.get("options") or {}).items()]
    if "of_rollout" in row:
        items.append(f"{row['of_rollout']:.0%} of rollout")
    return sep.join(items)


def _number(value, spec: str) -> str:
    return "" if value is None else format(value, spec)


def table(result: dict) -> str:
    """The quick table of `bioimp.bench.run`: the device, then one line per backend.

    Args:
      result: a benchmark result.

    Returns:
      The table's lines, joined by newlines.
    """
    lines = [
        _device_line(result["environment"]),
        f"{'backend':<8} {'batch':>7} {'steps':>6} {'compile s':>10} {'run s':>8} {'steps/s':>12}",
    ]
    for r in result["results"]:
        lines.append(
            f"{r['backend']:<8} {r['batch']:>7} {r['steps']:>6} {r['compile_s']:>10.2f} "
            f"{r['run_s']:>8.3f} {r['steps_per_s']:>12,.0f}"
        )
    return "\n".join(lines)


def row_line(row: dict) -> str:
    """One suite row for a terminal, as it lands.

    A parity row reads as a verdict, a profile row as its kernel summary
    (`profiling.format_summary`), every other row as backend, mode, batch, steps, compile
    seconds, steps/s, bytes per configuration-step and options; ``env`` settings follow in
    brackets.

    Args:
      row: a row of `bioimp.bench.suite`.

    Returns:
      The text (more than one line for a profile row).
    """
    env = " ".join(f"{k}={v}" for k, v in (row.get("env") or {}).items())
    if env:
        return row_line({k: v for k, v in row.items() if k != "env"}) + f"  [{env}]"
    if row["mode"] == "parity":
        verdict = "within" if row["within_tolerance"] else "OUTSIDE"
        return (
            f"parity   {row['batch']} x {row['steps']} on {row['device']}: max relative "
            f"error {row['max_rel_error']:.2e} ({verdict} {row['tolerance']:g}) vs the C "
            "backend"
        )
    if row["mode"] == "fit-host":
        return (
            f"fit-host {row['batch']} starts: the fit loop's bookkeeping and update take "
            f"{row['ms_per_iteration']:.1f} ms an iteration"
        )
    if "profile" in row:
        return (
            f"{row['backend']} {row['mode']} batch {row['batch']} x {row['steps']} steps "
            f"{_options(row)}\n" + profiling.format_summary(row["profile"])
        )
    kernels = row.get("kernels_per_step")
    return (
        f"{row['backend']:<8} {row['mode']:<14} {row['batch']:>7} {row['steps']:>5} "
        f"{row.get('compile_s', 0.0):>8.2f} {_number(row.get('steps_per_s'), ',.0f'):>14} "
        f"{_number(row.get('bytes_per_config_step'), ',.1f'):>10} "
        + (f"{kernels} kernels/step " if kernels is not None else "")
        + _options(row)
    )


def markdown(result: dict) -> str:
    """A suite result as markdown: the device, a table of the timed rows, then the parity
    verdicts and the kernel profiles.

    Args:
      result: a benchmark result.

    Returns:
      The markdown text.
    """
    lines = [
        _device_line(result["environment"], mjx=True),
        "",
        "| backend | mode | batch | steps | compile s | steps/s | B per config-step | "
        "kernels per step | options |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    rows = result["results"]
    for r in rows:
        if "profile" in r or r["mode"] == "parity":
            continue
        lines.append(
            f"| {r['backend']} | {r['mode']} | {r['batch']:,} | {r['steps']} | "
            f"{r.get('compile_s', 0.0):.2f} | {_number(r.get('steps_per_s'), ',.0f')} | "
            f"{_number(r.get('bytes_per_config_step'), ',.1f')} | "
            f"{_number(r.get('kernels_per_step'), ',.0f')} | {_options(r, ', ')} |"
        )
    for r in rows:
        if r["mode"] == "parity":
            lines += ["", row_line(r)]
    for r in rows:
        if "profile" in r:
            title = (
                f"{r['backend']} {r['mode']}, {r['batch']:,} x {r['steps']} steps "
                f"{_options(r, ', ')}"
            )
            lines += ["", title, "```", profiling.format_summary(r["profile"]), "```"]
    return "\n".join(lines)


def write_json(result: dict, path: str) -> None:
    """Write a result as JSON, atomically (`bioimp.provenance.write_json`).

    Args:
      result: a benchmark result.
      path: the file.
    """
    provenance.write_json(path, result)


def write_markdown(result: dict, path: str) -> None:
    """Write `markdown` of a result, atomically.

    Args:
      result: a benchmark result.
      path: the file.
    """
    provenance.write_text(path, markdown(result) + "\n")


def append_row(path: str, row: dict) -> None:
    """Append one row as a JSON line, so a long suite stopped midway keeps what it measured.

    Args:
      path: the JSON-lines file (created if absent).
      row: a suite row.
    """
    with open(path, "a") as fh:
        fh.write(json.dumps(row, default=str) + "\n")
