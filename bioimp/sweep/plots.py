"""Figures of a finished sweep (`bioimp plot OUT`): Pareto scatter, response curves, heatmaps."""

from __future__ import annotations

import itertools
import os

import numpy as np
from matplotlib import ticker

from bioimp import figures
from bioimp.errors import BioimpError
from bioimp.sweep import results

plt = figures.plt


def _title(meta, table, what: str) -> str:
    partial = results.completeness(table, meta)
    return f"{meta['spec']['name']}: {what}" + (f"\n({partial})" if partial else "")


def pareto(table, meta, path) -> str:
    rmse = table["rmse"].to_numpy()
    effort = table["effort"].to_numpy()
    score = table["score"].to_numpy()
    ok = np.isfinite(score)  # neither diverged nor saturated (`evaluate.failed`)
    front = results.pareto_front(np.where(ok, rmse, np.inf), effort)
    fig, ax = plt.subplots(figsize=(6.5, 4.8))
    ax.scatter(
        rmse[ok], effort[ok], s=10, c="0.6", label=f"configurations ({ok.sum()})"
    )
    if ok.any():
        ax.plot(
            rmse[front],
            effort[front],
            "C3o-",
            ms=5,
            lw=1.2,
            label=f"Pareto front ({len(front)})",
        )
        best = int(np.argmin(score))
        ax.scatter(
            rmse[best],
            effort[best],
            marker="*",
            s=180,
            c="C0",
            zorder=5,
            label="best score",
        )
        ax.legend(fontsize=8)
        if np.all(effort[ok] > 0) and effort[ok].max() / effort[ok].min() > 50:
            ax.set_yscale("log")
    else:
        ax.text(
            0.5,
            0.5,
            f"all {len(score)} configurations failed\n(diverged or saturated)",
            ha="center",
            va="center",
            transform=ax.transAxes,
        )
    ax.set_xlabel("tracking RMSE (rad)")
    ax.set_ylabel("effort, mean ||tau_c||^2 ((N m)^2)")
    ax.set_title(
        _title(meta, table, f"tracking vs effort ({int((~ok).sum())} failed)"),
        fontsize=10,
    )
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return figures.save(fig, path, dpi=120)


def responses(table, meta, path) -> str:
    """Score, RMSE and effort against each axis: lines through a grid's means, or for sampled
    designs a scatter with the mean per value or per bin (`response_curve`). Panels of a sweep
    whose every configuration failed say so."""
    axes = results.axis_columns(meta)
    grid = meta["spec"]["design"] == "grid"
    width = max(3.2 * len(axes) + 0.6, 7.0)  # room for the title with one axis
    fig, grid_axes = plt.subplots(
        3, len(axes), figsize=(width, 7.5), squeeze=False, sharey="row"
    )
    metrics = (
        ("rmse", "RMSE (rad)"),
        ("effort", "effort ((N m)^2)"),
        ("score", "score"),
    )
    finite = np.isfinite(table["score"].to_numpy())
    for c, name in enumerate(axes):
        x = table[name].to_numpy()
        log_x = any(
            a["name"] == name and a["scale"] == "log" for a in meta["spec"]["axes"]
        )
        for r, (metric, label) in enumerate(metrics):
            ax = grid_axes[r, c]
            y = table[metric].to_numpy().astype(float)
            if grid:
                levels = np.unique(x)
                mean = [
                    np.mean(y[(x == v) & finite])
                    if np.any((x == v) & finite)
                    else np.nan
                    for v in levels
                ]
                ax.plot(levels, mean, "C0o-", ms=4)
            else:
                ax.scatter(x[finite], y[finite], s=6, c="0.6")
                xs, ys = response_curve(x, y, finite, log_x)
                ax.plot(xs, ys, "C3o-", lw=1.5, ms=3)
            if not finite.any():
                ax.text(
                    0.5,
                    0.5,
                    "every configuration failed",
                    ha="center",
                    va="center",
                    transform=ax.transAxes,
                    color="C3",
                )
            if log_x:
                ax.set_xscale("log")
                ax.xaxis.set_minor_formatter(ticker.NullFormatter())
                ax.xaxis.set_major_formatter(ticker.FormatStrFormatter("%.3g"))
                if (
                    len(np.unique(x)) <= 8
                ):  # a decade's ticks would name none of the values
                    ax.set_xticks(np.unique(x))
            ax.grid(alpha=0.3)
            if c == 0:
                ax.set_ylabel(label)
            if r == 2:
                ax.set_xlabel(name)
    fig.suptitle(_title(meta, table, "response to each axis (mean over the others)"))
    fig.tight_layout()
    return figures.save(fig, path)


def response_curve(x, y, finite, log_x, bins: int = 8):
    """A sampled design's mean of ``y`` along ``x`` (the sound configurations only): per
    distinct value where there are at most ``bins`` of them (a values axis, a small design),
    else per bin (in log x for a log axis), placed at each bin's mean x; empty bins left out."""
    levels = np.unique(x)
    if len(levels) <= bins:
        groups = [x == v for v in levels]
    else:
        edges = (
            np.geomspace(x.min(), x.max(), bins + 1)
            if log_x
            else np.linspace(x.min(), x.max(), bins + 1)
        )
        idx = np.clip(np.digitize(x, edges) - 1, 0, bins - 1)
        groups = [idx == b for b in range(bins)]
    groups = [g & finite for g in groups if np.any(g & finite)]
    return (
        np.array([np.mean(x[g]) for g in groups]),
        np.array([np.mean(y[g]) for g in groups]),
    )


def score_grid(table, a: str, b: str):
    """The mean score of the sound configurations over the other axes, for each pair of
    values of grid axes ``a`` (columns) and ``b`` (rows): ``(values_a, values_b, grid,
    failed)``, where ``failed[j, i]`` counts the configurations of the cell that failed
    (diverged or saturated) and a cell whose every configuration failed holds NaN."""
    score = table["score"].to_numpy()
    xa, xb = table[a].to_numpy(), table[b].to_numpy()
    va, vb = np.unique(xa), np.unique(xb)
    grid = np.full((len(vb), len(va)), np.nan)
    failed = np.zeros((len(vb), len(va)), int)
    for i, u in enumerate(va):
        for j, w in enumerate(vb):
            cell = (xa == u) & (xb == w)
            sound = cell & np.isfinite(score)
            failed[j, i] = int(cell.sum() - sound.sum())
            if sound.any():
                grid[j, i] = score[sound].mean()
    return va, vb, grid, failed


def heatmaps(table, meta, out_dir) -> list[str]:
    """Mean score over the other axes for each pair of grid axes; a cell whose every
    configuration failed is hatched grey and named in the legend."""
    if meta["spec"]["design"] != "grid":
        return []
    paths = []
    for a, b in itertools.combinations(results.axis_columns(meta), 2):
        va, vb, grid, failed = score_grid(table, a, b)
        if len(va) < 2 or len(vb) < 2:
            continue
        fig, ax = plt.subplots(figsize=(5.5, 4.5))
        im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
        dead = np.argwhere(np.isnan(grid))
        for j, i in dead:
            figures.mark_missing(ax, i - 0.5, j - 0.5, 1, 1)
        if len(dead):
            ax.legend(
                handles=[figures.missing_handle("every configuration failed")],
                loc="upper center",
                bbox_to_anchor=(0.5, -0.2),
                fontsize=8,
                frameon=False,
            )
        ax.set_xticks(range(len(va)), [f"{v:.3g}" for v in va], rotation=45, fontsize=7)
        ax.set_yticks(range(len(vb)), [f"{v:.3g}" for v in vb], fontsize=7)
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        fig.colorbar(im, ax=ax, label="mean score of the sound ones (lower is better)")
        what = f"score over {a} x {b}"
        if failed.any():
            what += f" ({int(failed.sum())} failed)"
        ax.set_title(_title(meta, table, what), fontsize=10)
        fig.tight_layout()
        paths.append(figures.save(fig, os.path.join(out_dir, f"heatmap-{a}-{b}.png")))
    return paths


def plot_all(sweep_dir) -> list[str]:
    table = results.load(sweep_dir)
    meta = results.metadata(sweep_dir)
    out = os.path.join(os.fspath(sweep_dir), "plots")
    if os.path.islink(out) or (os.path.exists(out) and not os.path.isdir(out)):
        raise BioimpError(
            f"out: {out} is a symbolic link or not a directory; the figures are written only "
            "inside the sweep's own directory: remove it, then plot again"
        )
    os.makedirs(out, exist_ok=True)
    paths = [
        pareto(table, meta, os.path.join(out, "pareto.png")),
        responses(table, meta, os.path.join(out, "responses.png")),
    ]
    return paths + heatmaps(table, meta, out)
