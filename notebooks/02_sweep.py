# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Gain sweeps: tracking against effort
#
# The published gains are one point in a large space. `bioimp.sweep` runs thousands of gain
# configurations of a task, each a full closed-loop simulation, and scores them:
# `score = tracking * rmse + effort * effort` (lower is better), infinite for a configuration
# that diverged or whose motors sat at their torque limit in more than 5 % of the steps.
#
# This notebook runs the quickstart sweep (`sweeps/quickstart.toml`: a Sobol design of 256
# configurations over pi, beta.scale, alpha.scale and a, around the pouring gains of Sec. 4.1),
# draws its Pareto front of tracking RMSE against effort, then builds a grid sweep in code and
# maps the score over two axes.
#
# `BIOIMP_SMOKE=1` shrinks both sweeps (16 and 9 configurations, 0.3 s each). At full size the
# two take about half a minute on a 2-core CPU with the MuJoCo C backend, used here; on a GPU,
# pass `backend="mjx"`.

# %%
import os
import pathlib
import tempfile
import tomllib

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import LogNorm

import bioimp
from bioimp import sweep, tasks

SMOKE = os.environ.get("BIOIMP_SMOKE") == "1"
OUT = (
    pathlib.Path(
        os.environ.get("BIOIMP_NOTEBOOK_OUT")
        or tempfile.mkdtemp(prefix="bioimp-notebooks-")
    )
    / "02_sweep"
)
# the repository's spec files: this notebook runs from notebooks/ or from the repository root
ROOT = next(
    p
    for p in (pathlib.Path.cwd(), *pathlib.Path.cwd().parents)
    if (p / "sweeps" / "quickstart.toml").is_file()
)
BACKEND = "mujoco"  # the C engine: the quicker one on a CPU
print(f"bioimp {bioimp.__version__}, smoke={SMOKE}, outputs in {OUT}")

# %% [markdown]
# ## The quickstart sweep
#
# A spec is a TOML file (`bioimp/sweep/spec.py`'s docstring has the format);
# `sweep.load_spec` reads and checks it. To shrink it, the same table is passed through
# `sweep.spec.from_dict` with fewer samples and a shorter horizon.

# %%
QUICKSTART = ROOT / "sweeps" / "quickstart.toml"
print(QUICKSTART.read_text())
spec = sweep.load_spec(QUICKSTART)
if SMOKE:
    raw = tomllib.loads(QUICKSTART.read_text()) | {"samples": 16, "duration": 0.3}
    spec = sweep.spec.from_dict(raw, base_dir=str(QUICKSTART.parent))
axes = [a.name for a in spec.axes]
print(f"{spec.samples} configurations over {', '.join(axes)}, {spec.design} design")

quick_dir = OUT / "quickstart"
manifest = sweep.run(spec, quick_dir, backend=BACKEND, overwrite=True, progress=False)
print(
    f"{manifest['configs_done']} configurations x {manifest['n_steps']} steps in "
    f"{manifest['wall_s']:.1f} s ({manifest['steps_per_s'] / 1e3:.0f}k steps/s)"
)
table = sweep.results.load(quick_dir)  # a pyarrow Table, one row per configuration
print(sweep.results.format_best(table, axes, k=5))

# %% [markdown]
# For comparison, the published gains themselves (every factor 1) over the same horizon:

# %%
task = tasks.get("pouring")
n_steps = manifest["n_steps"]
paper = bioimp.simulate(
    task.model(), task.reference(), task.make_gains(), n_steps=n_steps, backend=BACKEND
).metrics
w = spec.score
paper_score = w["tracking"] * float(paper["rmse"]) + w["effort"] * float(
    paper["effort"]
)
print(
    f"published gains: RMSE {float(paper['rmse']):.4f} rad, effort "
    f"{float(paper['effort']):.3f} (N m)^2, score {paper_score:.4f}"
)

# %% [markdown]
# ## The Pareto front of tracking against effort
#
# A configuration is on the front when no other one has both a lower RMSE and a lower effort
# (`sweep.results.pareto_front`); failed configurations are left out.

# %%
rmse = table["rmse"].to_numpy()
effort = table["effort"].to_numpy()
score = table["score"].to_numpy()
beta_scale = table["beta.scale"].to_numpy()
ok = np.isfinite(score)
front = sweep.results.pareto_front(np.where(ok, rmse, np.inf), effort)
best = int(np.argmin(score))

fig, ax = plt.subplots(figsize=(7.5, 5))
sc = ax.scatter(
    rmse[ok], effort[ok], c=beta_scale[ok], s=14, cmap="viridis", norm=LogNorm()
)
fig.colorbar(sc, ax=ax, label="beta.scale (factor on the published beta)")
ax.plot(
    rmse[front],
    effort[front],
    "C3o-",
    ms=4,
    lw=1.2,
    label=f"Pareto front ({len(front)})",
)
ax.scatter(
    rmse[best], effort[best], marker="*", s=220, c="C1", zorder=5, label="best score"
)
ax.scatter(
    float(paper["rmse"]),
    float(paper["effort"]),
    marker="X",
    s=120,
    c="k",
    zorder=5,
    label="published gains",
)
ax.set_yscale("log")
ax.set_xlabel("tracking RMSE (rad)")
ax.set_ylabel("effort, mean ||tau_c||^2 ((N m)^2)")
ax.set_title(f"{spec.name}: {int(ok.sum())} configurations, {int((~ok).sum())} failed")
ax.grid(alpha=0.3)
ax.legend(fontsize=8)
fig.tight_layout()

shown = front[np.unique(np.linspace(0, len(front) - 1, 10).round().astype(int))]
print(
    f"{len(front)} configurations on the front; from the most accurate to the cheapest:"
)
print("  rmse (rad)  effort ((N m)^2)  axes")
for i in shown:
    values = ", ".join(f"{a} {table[a][i].as_py():.3g}" for a in axes)
    print(f"  {rmse[i]:10.4f}  {effort[i]:16.3f}  {values}")

# %% [markdown]
# `sweep.plots.plot_all` draws the sweep's standard figures into `OUT/plots/` (`bioimp plot`
# does the same from the command line): the Pareto scatter and the response of every metric to
# each axis.

# %%
for path in sweep.plots.plot_all(quick_dir):
    print(path)

# %% [markdown]
# ## A grid sweep built in code, and its score over two axes
#
# The spec is a plain dict here, checked by the same code as a file. beta.scale multiplies the
# task's per-joint beta (how fast the error raises stiffness, Eq. 22) and alpha.scale its alpha
# (how fast the error builds feedforward torque, Eq. 26).

# %%
num = 3 if SMOKE else 8
grid_raw = {
    "name": "pouring_beta_alpha",
    "task": "pouring",
    "design": "grid",
    "seed": 0,
    "axes": {
        "beta.scale": {"range": [0.25, 4.0], "num": num, "scale": "log"},
        "alpha.scale": {"range": [0.25, 4.0], "num": num, "scale": "log"},
    },
    "score": {"tracking": 1.0, "effort": 0.005},
}
if SMOKE:
    grid_raw["duration"] = 0.3
grid_spec = sweep.spec.from_dict(grid_raw)
grid_dir = OUT / "grid"
sweep.run(grid_spec, grid_dir, backend=BACKEND, overwrite=True, progress=False)
grid = sweep.results.load(grid_dir)
print(sweep.results.format_best(grid, ["beta.scale", "alpha.scale"], k=3))

# %%
xa, xb = grid["beta.scale"].to_numpy(), grid["alpha.scale"].to_numpy()
va, vb = np.unique(xa), np.unique(xb)


def on_grid(column):
    values = grid[column].to_numpy().astype(float)
    out = np.full((len(vb), len(va)), np.nan)
    for i, a in enumerate(va):
        for j, b in enumerate(vb):
            out[j, i] = values[(xa == a) & (xb == b)][0]
    return out


fig, axs = plt.subplots(1, 3, figsize=(14, 4.2))
panels = (
    ("score", "score (lower is better)"),
    ("rmse", "tracking RMSE (rad)"),
    ("effort", "effort ((N m)^2)"),
)
for ax, (column, label) in zip(axs, panels, strict=True):
    values = on_grid(column)
    values = np.where(np.isfinite(values), values, np.nan)  # failed: blank
    im = ax.imshow(values, origin="lower", aspect="auto", cmap="viridis")
    ax.set_xticks(range(len(va)), [f"{v:.2g}" for v in va], rotation=45)
    ax.set_yticks(range(len(vb)), [f"{v:.2g}" for v in vb])
    ax.set_xlabel("beta.scale")
    ax.set_ylabel("alpha.scale")
    ax.set_title(label)
    fig.colorbar(im, ax=ax)
    if column == "score" and np.isfinite(values).any():
        j, i = np.unravel_index(np.nanargmin(values), values.shape)
        ax.plot(i, j, "r*", ms=14)
fig.suptitle("pouring: beta.scale x alpha.scale grid (pi, a, b, K limits as published)")
fig.tight_layout()

for path in sweep.plots.plot_all(grid_dir):  # pareto, responses and heatmap-<a>-<b>.png
    print(path)

# %% [markdown]
# ## What the sweeps show
#
# At full size (5 s of pouring per configuration, C backend; 256 + 64 configurations):
#
# - The published gains score 0.061 (RMSE 0.040 rad, effort 4.2 (N m)^2). No configuration of
#   the quickstart sweep fails, and 96 of the 256 score better than the published gains. The
#   best scores 0.047 (RMSE 0.036 rad, effort 2.2 (N m)^2), with pi 0.81, beta.scale 0.42,
#   alpha.scale 2.5 and a 0.08: less stiffness and more feedforward torque than published.
# - The Pareto front (57 configurations) runs from an RMSE of 0.017 rad at an effort of
#   26 (N m)^2 to an RMSE of 0.064 rad at 1.0 (N m)^2. Along it beta.scale rises towards the
#   accurate end (above 2 for an RMSE under 0.02 rad): stiffness buys accuracy at a high price
#   in torque. With a weight of 0.005 on effort, the best score sits at the knee of the front,
#   on the cheap side.
# - On the grid, the RMSE falls as beta.scale grows at every alpha.scale (0.060 to 0.025 rad at
#   alpha.scale 0.25), while the effort grows over twentyfold (1.1 to 23 (N m)^2). alpha.scale
#   lowers the RMSE too while beta.scale is small (0.060 to 0.035 rad from alpha.scale 0.25 to
#   1.8 at beta.scale 0.25), more cheaply, but at alpha.scale 4 the effort jumps to
#   11 (N m)^2 and the error rises again. The score is lowest (0.048) at beta.scale 0.25 and
#   alpha.scale 1.2-1.8, is nearly flat in beta.scale up to about 0.5, and worsens steadily
#   with beta.scale beyond 0.8 whatever alpha.scale is.
