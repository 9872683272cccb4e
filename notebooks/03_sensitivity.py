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
# # Which gains matter? Morris, Sobol, DGSM and local elasticities
#
# The adaptation law has many knobs: the scalar gains pi, delta, a and b (Eqs. 18, 25) and the
# per-joint rates alpha and beta and stiffness limits K_min and K_max (Eqs. 22, 26).
# `bioimp.sensitivity` ranks them three ways, from specs that are sweep specs without a design:
#
# - **Morris screening** (`method = "morris"`): elementary effects along random one-at-a-time
#   trajectories; mu* is the mean absolute effect, sigma its spread (non-linearity or
#   interaction). Cheap: (D + 1) runs per trajectory.
# - **Sobol indices** (`method = "sobol"`): the share of the metric's variance due to a factor
#   alone (S1) and with all its interactions (ST). Costly: N (D + 2) runs, so it is run on the
#   top factors of the screening only.
# - **DGSM** (`method = "dgsm"`): derivative-based global measures, the mean squared
#   derivative of the metric over the ranges, each sample's derivatives by forward-mode autodiff
#   through the MJX loop; vi / (pi^2 Var) is an upper bound on ST, from far fewer samples.
# - **Local elasticities** (`method = "local"`): d log(metric) / d log(parameter) at the
#   published gains, by forward-mode autodiff through the MJX loop.
#
# SALib draws the samples and computes the Morris and Sobol indices; the samples run as a sweep.
# `BIOIMP_SMOKE=1` shrinks every study (a few samples, 0.3 s of movement, 0.01 s for the
# elasticities and DGSM); at full size the four take about two minutes on a 2-core CPU (Morris
# and Sobol on the C backend; DGSM and the elasticities on MJX, much of their time the compile).

# %%
import os
import pathlib
import tempfile
import tomllib

import matplotlib.pyplot as plt
import numpy as np

import bioimp
from bioimp import sensitivity

SMOKE = os.environ.get("BIOIMP_SMOKE") == "1"
OUT = (
    pathlib.Path(
        os.environ.get("BIOIMP_NOTEBOOK_OUT")
        or tempfile.mkdtemp(prefix="bioimp-notebooks-")
    )
    / "03_sensitivity"
)
ROOT = next(
    p
    for p in (pathlib.Path.cwd(), *pathlib.Path.cwd().parents)
    if (p / "studies" / "pouring_morris.toml").is_file()
)
STUDIES = ROOT / "studies"
# Morris and Sobol samples on the C engine; `local` always runs on MJX
BACKEND = "mujoco"
METRICS = ["rmse", "effort", "score"]
print(f"bioimp {bioimp.__version__}, smoke={SMOKE}, outputs in {OUT}")


def table_of(meta, metric, index):
    """{parameter: (value, 95 % half-width)} of one index of one metric."""
    names, values, conf = sensitivity.methods.select(meta["indices"], metric, index)
    return {n: (v, c) for n, v, c in zip(names, values, conf, strict=True)}


# %% [markdown]
# ## Morris screening of every scalar gain and per-joint scale factor
#
# The study `studies/pouring_morris.toml`: 8 factors, each over a factor of 4 to 16 around its
# published value on a log scale, the first second of pouring.

# %%
morris_raw = tomllib.loads((STUDIES / "pouring_morris.toml").read_text())
morris_raw["metrics"] = METRICS
if SMOKE:
    morris_raw |= {
        "duration": 0.3,
        "morris": {"trajectories": 2, "levels": 4, "bootstrap": 50},
    }
morris_spec = sensitivity.spec.from_dict(morris_raw, base_dir=str(STUDIES))
print(f"{len(morris_spec.unit)} runs over {', '.join(morris_spec.names)}")
morris = sensitivity.run(
    morris_spec, OUT / "morris", backend=BACKEND, overwrite=True, progress=False
)
print(f"evaluated in {morris['evaluation_wall_s']:.1f} s")
mu_star = table_of(morris, "score", "mu_star")
sigma = table_of(morris, "score", "sigma")
ranked = sorted(mu_star, key=lambda n: -mu_star[n][0])
print("score: parameter, mu* +- 95 %, sigma")
for n in ranked:
    print(f"  {n:12s} {mu_star[n][0]:.4f} +- {mu_star[n][1]:.4f}  {sigma[n][0]:.4f}")

# %%
fig, axs = plt.subplots(1, len(METRICS), figsize=(5 * len(METRICS), 4.3))
for ax, metric in zip(axs, METRICS, strict=True):
    ms = table_of(morris, metric, "mu_star")
    sg = table_of(morris, metric, "sigma")
    names = list(ms)
    x = np.array([ms[n][0] for n in names])
    y = np.array([sg[n][0] for n in names])
    ax.errorbar(x, y, xerr=[ms[n][1] for n in names], fmt="o", capsize=2)
    for n, xi, yi in zip(names, x, y, strict=True):
        ax.annotate(n, (xi, yi), fontsize=7, xytext=(3, 3), textcoords="offset points")
    top = max(x.max(), y.max(), 1e-12) * 1.1
    ax.plot([0, top], [0, top], ":", c="0.6", lw=0.8, label="sigma = mu*")
    ax.set_xlabel(f"mu* ({metric} per unit of the factor's log range)")
    ax.set_ylabel("sigma")
    ax.set_title(f"Morris: {metric}")
    ax.grid(alpha=0.3)
axs[0].legend(fontsize=8)
fig.suptitle("pouring, first second: Morris screening (95 % intervals of mu*)")
fig.tight_layout()

# %% [markdown]
# ## Sobol indices of the top factors
#
# The five factors with the largest mu* of the score (two in smoke mode) go into a Sobol study
# like `studies/pouring_sobol.toml`, over the same ranges.

# %%
n_top = 2 if SMOKE else 5
top = ranked[:n_top]
sobol_raw = tomllib.loads((STUDIES / "pouring_sobol.toml").read_text())
sobol_raw["metrics"] = METRICS
sobol_raw["axes"] = {n: morris_raw["axes"][n] for n in top}
if SMOKE:
    sobol_raw |= {"duration": 0.3, "sobol": {"base_samples": 4, "bootstrap": 20}}
sobol_spec = sensitivity.spec.from_dict(sobol_raw, base_dir=str(STUDIES))
print(f"{len(sobol_spec.unit)} runs over {', '.join(sobol_spec.names)}")
sobol = sensitivity.run(
    sobol_spec, OUT / "sobol", backend=BACKEND, overwrite=True, progress=False
)
print(f"evaluated in {sobol['evaluation_wall_s']:.1f} s")
for metric in METRICS:
    s1, st = table_of(sobol, metric, "S1"), table_of(sobol, metric, "ST")
    cells = ", ".join(
        f"{n} {st[n][0]:.2f} +- {st[n][1]:.2f} (S1 {s1[n][0]:.2f})" for n in top
    )
    print(f"{metric} ST: {cells}")

# %% [markdown]
# ## DGSM on the same factors
#
# The same factors and ranges as the Sobol study, 64 points of a Sobol' sequence (2 in smoke
# mode); each point's derivatives along every factor come from one forward-mode run.

# %%
dgsm_raw = {k: v for k, v in sobol_raw.items() if k != "sobol"}
dgsm_raw |= {"name": "pouring_dgsm", "method": "dgsm", "dgsm": {"base_samples": 64}}
if SMOKE:
    dgsm_raw |= {"duration": 0.01, "dgsm": {"base_samples": 2, "bootstrap": 10}}
dgsm_spec = sensitivity.spec.from_dict(dgsm_raw, base_dir=str(STUDIES))
dgsm = sensitivity.run(dgsm_spec, OUT / "dgsm", overwrite=True, progress=False)
print(
    f"{len(dgsm_spec.unit)} samples in {dgsm['evaluation_wall_s']:.1f} s (the MJX compile "
    "included)"
)
bound = table_of(dgsm, "score", "dgsm")
for n in top:
    print(f"  {n:12s} DGSM bound {bound[n][0]:.3f} +- {bound[n][1]:.3f}")

# %% [markdown]
# ## Local elasticities at the published gains
#
# Same factors as the screening, but one point: the published gains (each `.scale` factor at 1).
# The elasticity is the relative change of the metric per relative change of the parameter;
# one forward-mode tangent per parameter goes through the MJX loop.

# %%
local_raw = {k: v for k, v in morris_raw.items() if k not in ("morris", "seed")}
local_raw |= {"name": "pouring_local", "method": "local"}
if SMOKE:
    local_raw["duration"] = 0.01
local_spec = sensitivity.spec.from_dict(local_raw, base_dir=str(STUDIES))
local = sensitivity.run(local_spec, OUT / "local", overwrite=True, progress=False)
print(
    f"{local['n_steps']} steps in {local['evaluation_wall_s']:.1f} s (the MJX compile "
    f"included); nominal metrics {local['nominal_metrics']}"
)
elasticity = table_of(local, "score", "elasticity")
print(f"{'parameter':12s} " + " ".join(f"{m:>8s}" for m in METRICS))
for n in sorted(elasticity, key=lambda n: -abs(elasticity[n][0])):
    cells = " ".join(f"{table_of(local, m, 'elasticity')[n][0]:+8.3f}" for m in METRICS)
    print(f"{n:12s} {cells}")

# %% [markdown]
# ## The three side by side
#
# The indices measure different things, so each panel ranks the factors by its own index for
# the score: Morris mu* (mean absolute effect over the whole ranges), Sobol ST (share of the
# variance, top factors only), the DGSM bound on ST (top factors only) and the elasticity at the
# published gains (signed: a positive one raises the score, i.e. worsens it).

# %%
names = morris_spec.names
sobol_st = table_of(sobol, "score", "ST")
panels = (
    ("Morris mu*", "score per unit of log range", mu_star),
    ("Sobol ST", "share of the score's variance", sobol_st),
    ("DGSM", "vi / (pi^2 Var), >= ST", bound),
    ("elasticity", "d log score / d log parameter", elasticity),
)
fig, axs = plt.subplots(1, 4, figsize=(17, 4.2), sharey=True)
y = np.arange(len(names))
for ax, (label, unit, index) in zip(axs, panels, strict=True):
    values = np.array([index.get(n, (np.nan, np.nan))[0] for n in names], float)
    half = np.array([index.get(n, (np.nan, np.nan))[1] for n in names], float)
    ax.barh(
        y,
        np.nan_to_num(values),
        xerr=np.nan_to_num(half) if np.nansum(half) > 0 else None,
        color="C0",
        capsize=2,
    )
    for yi, v in zip(y, values, strict=True):
        if not np.isfinite(v):
            ax.text(0, yi, " not studied", va="center", fontsize=7, c="0.4")
    ax.axvline(0, c="0.5", lw=0.6)
    ax.set_xlabel(unit)
    ax.set_title(label)
    ax.grid(axis="x", alpha=0.3)
axs[0].set_yticks(y, names)
axs[0].invert_yaxis()  # shared: the first factor on top in all three
fig.suptitle(
    "pouring, first second: sensitivity of the score (tracking rmse + 0.005 effort)"
)
fig.tight_layout()

print(f"{'parameter':12s} {'mu*':>8s} {'ST':>8s} {'DGSM':>8s} {'elast.':>8s}")
for n in names:
    st = sobol_st.get(n, (np.nan,))[0]
    b = bound.get(n, (np.nan,))[0]
    print(f"{n:12s} {mu_star[n][0]:8.4f} {st:8.3f} {b:8.3f} {elasticity[n][0]:+8.4f}")

# %% [markdown]
# Each study also wrote its indices (`indices.parquet`, `indices.csv`), a summary
# (`sensitivity.json`) and its figures under `OUT/<study>/`:

# %%
for study in ("morris", "sobol", "dgsm", "local"):
    print(study, sorted(p.name for p in (OUT / study).iterdir()))

# %% [markdown]
# ## What the indices say
#
# At full size (the first second of pouring, C backend for the samples):
#
# - **Morris** (8 factors, 20 trajectories, 180 runs) ranks beta.scale (mu* 0.099 +- 0.031) and
#   pi (0.089 +- 0.021) first for the score, then a (0.032) and b (0.020); k_min.scale (0.015)
#   and alpha.scale (0.014) follow, delta hardly matters and K_max.scale not at all (0.001 +-
#   0.003): K never reaches K_max in this movement. sigma is of the order of mu* for the leading
#   factors (0.072 for beta.scale, 0.046 for pi): their effects depend on where the others are.
#   For the RMSE alone, pi, alpha.scale and beta.scale lead.
# - **Sobol** on the top five of that ranking (beta.scale, pi, a, b, k_min.scale; 256 base
#   samples, 1,792 runs) confirms it: the score's ST is 0.67 +- 0.13 for beta.scale and 0.33 +-
#   0.10 for pi, then a 0.08, b 0.03 and k_min.scale 0.01. The RMSE's variance is shared between
#   pi (ST 0.44) and beta.scale (0.39), the effort's is mostly beta.scale's (0.64): beta raises
#   stiffness and effort with it, and the effort drives the score's ranking. (The README's study,
#   `studies/pouring_sobol.toml`, takes alpha.scale in place of k_min.scale, whose mu* is
#   almost the same.)
# - **Local elasticities** at the published gains put the same two factors first, in the other
#   order: a 1 % larger pi raises the score by 0.47 %, a 1 % larger beta by 0.33 %; both lower
#   the RMSE (-0.23 and -0.09) but raise the effort more (+1.35 and +0.85). A larger a lowers
#   the score (-0.15): it relaxes stiffness faster and saves effort. K_max's elasticity is
#   exactly zero, the local counterpart of Morris's null effect: the K_max clip never acts.
#   The local view is that of one point: beta.scale's global rank comes from the whole 16-fold
#   range, where large betas drive the effort up.
