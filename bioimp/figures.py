"""Matplotlib figures of bioimp results (headless: the Agg backend, PNG files)."""

from __future__ import annotations

import os
import sys

import matplotlib

# No screen needed: Agg, unless a backend was chosen already (MPLBACKEND, as Jupyter's kernel
# sets for inline figures, or pyplot imported by the user's own code).
if not os.environ.get("MPLBACKEND") and "matplotlib.pyplot" not in sys.modules:
    matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def save(fig, path, dpi: int = 110) -> str:
    """Write ``fig`` as a PNG atomically (a reader never sees half a file) and close it."""
    import io

    from bioimp import provenance

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    close(fig)
    provenance.write_bytes(path, buffer.getvalue())
    return path


def close(fig) -> None:
    plt.close(fig)


# how a heatmap marks a cell with nothing to show (every run there failed, or no index)
MISSING = {"fc": "0.85", "ec": "0.45", "hatch": "xx"}


def mark_missing(ax, x: float, y: float, width: float, height: float) -> None:
    """Hatch the data rectangle from (x, y) in the `MISSING` style."""
    from matplotlib import patches

    ax.add_patch(patches.Rectangle((x, y), width, height, lw=0, **MISSING))


def missing_handle(label: str):
    """A legend entry in the `MISSING` style."""
    from matplotlib import patches

    return patches.Patch(label=label, **MISSING)


def reproduction(rep):
    """The layout of the paper's Figs. 3-5: one row per joint; columns angle (reference solid,
    measured dashed), stiffness K and feedforward torque u over time. Tasks with an external
    force get a last row with its components."""
    traces = {k: np.asarray(v) for k, v in rep.result.traces.items()}
    t = rep.times
    n = len(rep.joint_names)
    rows = n + (rep.wrench is not None)
    fig, axes = plt.subplots(
        rows, 3, figsize=(12, 1.55 * rows + 1.2), sharex=True, squeeze=False
    )
    columns = (
        ("angle (rad)", None),
        ("stiffness K (N m/rad)", "k"),
        ("feedforward u (N m)", "u"),
    )
    for j, joint in enumerate(rep.joint_names):
        ax = axes[j, 0]
        ax.plot(t, traces["x_r"][:, j], "k-", lw=1.4, label="reference")
        ax.plot(t, traces["q"][:, j], "C3--", lw=1.2, label="measured")
        for c, (_, key) in enumerate(columns[1:], start=1):
            axes[j, c].plot(t, traces[key][:, j], f"C{c - 1}-", lw=1.2)
        axes[j, 0].set_ylabel(joint, rotation=0, labelpad=18, fontweight="bold")
    for c, (title, _) in enumerate(columns):
        axes[0, c].set_title(title, fontsize=10)
    axes[0, 0].legend(fontsize=7, loc="best")
    if rep.wrench is not None:
        for c in (1, 2):
            axes[-1, c].remove()
        ax = axes[-1, 0]
        for i, label in enumerate(("F_x", "F_y", "F_z")):
            ax.plot(t, rep.wrench[:, i], lw=1.0, label=label)
        ax.set_ylabel("force\n(N)", rotation=0, labelpad=18)
        ax.legend(fontsize=7, ncol=3, loc="best")
        ax.set_xlabel("time (s)")
    for c in range(3):
        bottom = axes[n - 1, c] if (rep.wrench is not None and c) else axes[-1, c]
        bottom.set_xlabel("time (s)")
        bottom.xaxis.set_tick_params(labelbottom=True)
    for ax in fig.axes:
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    m = {k: np.asarray(v) for k, v in rep.result.metrics.items()}
    fig.suptitle(
        f"{rep.task.name} ({rep.task.source}): tracking RMSE {float(m['rmse']):.3g} rad, "
        f"effort {float(m['effort']):.3g} (N m)^2, backend {rep.result.backend}",
        fontsize=11,
    )
    fig.tight_layout()
    return fig
