"""Figures of a sensitivity study: Morris mu*-sigma, Sobol S1/ST or DGSM bars with intervals, a
heatmap, a tornado of one-at-a-time swings."""

from __future__ import annotations

import os

import numpy as np

from bioimp import figures
from bioimp.sensitivity.methods import MAIN_INDEX, select

plt = figures.plt


def _metrics(indices) -> list[str]:
    return list(dict.fromkeys(indices["metric"].to_pylist()))


def morris(spec, indices, path) -> str:
    metrics = _metrics(indices)
    fig, axes = plt.subplots(
        1, len(metrics), figsize=(4.6 * len(metrics), 4.2), squeeze=False
    )
    for ax, metric in zip(axes[0], metrics, strict=True):
        names, mu_star, conf = select(indices, metric, "mu_star")
        _, sigma, _ = select(indices, metric, "sigma")
        if not names:  # refused (sensitivity.json says why)
            ax.set_title(f"{metric}: not analysed")
            continue
        ax.errorbar(mu_star, sigma, xerr=conf, fmt="o", ms=5, capsize=2)
        for name, x, y in zip(names, mu_star, sigma, strict=True):
            ax.annotate(
                name, (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points"
            )
        top = max(float(np.max(mu_star)), float(np.max(sigma)), 1e-30) * 1.1
        ax.plot(
            [0, top], [0, top], ls=":", c="0.6", lw=0.8
        )  # sigma = mu*: strongly non-linear
        ax.set_xlabel("mu* (mean |elementary effect|)")
        ax.set_ylabel("sigma")
        ax.set_title(metric)
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"{spec.sweep.name}: Morris screening, {spec.settings['trajectories']} trajectories, "
        "95 % intervals of mu*"
    )
    fig.tight_layout()
    return figures.save(fig, path)


def sobol(spec, indices, path) -> str:
    metrics = _metrics(indices)
    fig, axes = plt.subplots(
        len(metrics), 1, figsize=(7.5, 2.6 * len(metrics)), squeeze=False
    )
    for ax, metric in zip(axes[:, 0], metrics, strict=True):
        names, s1, c1 = select(indices, metric, "S1")
        _, st, ct = select(indices, metric, "ST")
        if not names:  # refused (sensitivity.json says why)
            ax.set_title(f"{metric}: not analysed")
            continue
        x = np.arange(len(names))
        ax.bar(x - 0.2, s1, 0.4, yerr=c1, capsize=2, label="S1 (first order)")
        ax.bar(x + 0.2, st, 0.4, yerr=ct, capsize=2, label="ST (total)")
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(metric)
        ax.axhline(0, c="0.5", lw=0.6)
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(
        f"{spec.sweep.name}: Sobol indices, {spec.settings['base_samples']} base samples, "
        "95 % bootstrap intervals"
    )
    fig.tight_layout()
    return figures.save(fig, path)


def dgsm(spec, indices, path) -> str:
    metrics = _metrics(indices)
    fig, axes = plt.subplots(
        len(metrics), 1, figsize=(7.5, 2.6 * len(metrics)), squeeze=False
    )
    for ax, metric in zip(axes[:, 0], metrics, strict=True):
        names, bound, conf = select(indices, metric, "dgsm")
        if not names:
            ax.set_title(f"{metric}: not analysed")
            continue
        x = np.arange(len(names))
        ax.bar(x, bound, 0.6, yerr=conf, capsize=2, color="C2")
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(f"{metric}\nvi / (pi^2 Var)")
        ax.axhline(0, c="0.5", lw=0.6)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(
        f"{spec.sweep.name}: DGSM (upper bounds on ST), {spec.settings['base_samples']} "
        "samples, 95 % bootstrap intervals"
    )
    fig.tight_layout()
    return figures.save(fig, path)


def tornado(spec, indices, path) -> str:
    """Per metric, horizontal bars of its change with each parameter alone at the low and at
    the high end of its range (the others nominal), the largest swing on top."""
    metrics = _metrics(indices)
    fig, axes = plt.subplots(
        1,
        len(metrics),
        figsize=(4.4 * len(metrics), 0.35 * len(spec.names) + 1.8),
        squeeze=False,
    )
    for ax, metric in zip(axes[0], metrics, strict=True):
        names, low, _ = select(indices, metric, "oat_low")
        _, high, _ = select(indices, metric, "oat_high")
        low, high = (np.where(np.isfinite(v), v, np.nan) for v in (low, high))
        _, nominal, _ = select(indices, metric, "oat_nominal")
        order = np.argsort(
            np.nan_to_num(np.maximum(np.abs(low), np.abs(high)), nan=np.inf)
        )
        y = np.arange(len(order))
        ax.barh(y, low[order], color="C0", label="parameter at its low end")
        ax.barh(y, high[order], color="C3", alpha=0.8, label="at its high end")
        if (
            np.isnan(low).any() or np.isnan(high).any()
        ):  # room for the labels either side
            reach = max(np.abs(ax.get_xlim()))
            ax.set_xlim(-reach, reach)
        for row, i in enumerate(order):  # a run that failed there has no change to draw
            for v, side, ha in ((low[i], "low", "right"), (high[i], "high", "left")):
                if np.isnan(v):
                    ax.text(
                        0,
                        row,
                        f" failed at the {side} end ",
                        ha=ha,
                        va="center",
                        fontsize=7,
                        color="C3",
                    )
        ax.set_yticks(y, [names[i] for i in order], fontsize=8)
        ax.axvline(0, c="0.3", lw=0.8)
        ax.set_xlabel(f"change of {metric}")
        ax.set_title(f"{metric} (nominal {nominal[0]:.3g})" if len(nominal) else metric)
        ax.grid(axis="x", alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"{spec.sweep.name}: one at a time around the nominal point")
    fig.tight_layout()
    return figures.save(fig, path)


def heatmap(spec, indices, path, report=None) -> str:
    """Parameters x metrics of the method's main index; a metric without indices (refused, or
    constant: ``report``, sensitivity.json's per-metric entries) is a hatched column that says
    which."""
    metrics = _metrics(indices)
    index = MAIN_INDEX[spec.method]
    names = spec.names
    grid = np.full((len(names), len(metrics)), np.nan)
    for j, metric in enumerate(metrics):
        got, values, _ = select(indices, metric, index)
        if not got:  # refused: its column stays empty
            continue
        if spec.method == "morris" and np.max(values) > 0:
            values = values / np.max(
                values
            )  # mu* has the metric's units: normalise per metric
        for name, v in zip(got, values, strict=True):
            grid[names.index(name), j] = v
    fig, ax = plt.subplots(figsize=(1.4 * len(metrics) + 3, 0.4 * len(names) + 1.8))
    if spec.method == "local":  # elasticities have a sign
        top = float(np.nanmax(np.abs(grid))) or 1.0
        im = ax.imshow(grid, cmap="RdBu_r", aspect="auto", vmin=-top, vmax=top)
    else:
        im = ax.imshow(grid, cmap="viridis", aspect="auto", vmin=0)
    ax.set_xticks(range(len(metrics)), metrics)
    ax.set_yticks(range(len(names)), names, fontsize=8)
    for j, metric in enumerate(metrics):
        if np.isnan(grid[:, j]).all():
            status = (report or {}).get(metric, {}).get("status", "no indices")
            if status == "analysed":  # every index NaN (a local study at a nominal 0)
                status = "no finite index"
            figures.mark_missing(ax, j - 0.5, -0.5, 1, len(names))
            ax.text(
                j,
                (len(names) - 1) / 2,
                f"not analysed\n({status})",
                ha="center",
                va="center",
                fontsize=7,
                rotation=90 if len(names) > 3 else 0,
                bbox={"fc": "w", "ec": "none", "alpha": 0.8},
            )
    for i in range(len(names)):
        for j in range(len(metrics)):
            if np.isfinite(grid[i, j]):
                ax.text(
                    j,
                    i,
                    f"{grid[i, j]:.2f}",
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="w" if grid[i, j] < 0.6 * np.nanmax(grid) else "k",
                )
    label = {
        "morris": "mu* / the metric's largest mu*",
        "sobol": "ST",
        "dgsm": "DGSM bound vi / (pi^2 Var) >= ST",
        "local": "elasticity d log(metric) / d log(parameter)",
    }[spec.method]
    fig.colorbar(im, ax=ax, label=label)
    ax.set_title(f"{spec.sweep.name}: {label}")
    fig.tight_layout()
    return figures.save(fig, path)


def draw(spec, indices, out_dir, report=None) -> list[str]:
    """Every figure of the study; ``report`` (sensitivity.json's per-metric entries) names
    why a metric has no indices."""
    if spec.method == "local":
        return [heatmap(spec, indices, os.path.join(out_dir, "heatmap.png"), report)]
    main = {"morris": morris, "sobol": sobol, "dgsm": dgsm}[spec.method]
    return [
        main(spec, indices, os.path.join(out_dir, f"{spec.method}.png")),
        heatmap(spec, indices, os.path.join(out_dir, "heatmap.png"), report),
        tornado(spec, indices, os.path.join(out_dir, "tornado.png")),
    ]
