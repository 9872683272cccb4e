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
# # When the model is wrong: a nominal controller on a different arm
#
# The controller compensates the arm's dynamics with a model (Sec. 3.2, Eq. 7: gravity and
# Coriolis from the "known dynamics"); the adaptation of stiffness K and feedforward u exists for
# what that model gets wrong. In bioimp the simulated arm, the *plant*, can differ from the
# `model` the controller compensates with: `bioimp.simulate(..., plant=sim.plant_params(model,
# ...))` scales link masses and inertias, changes joint damping, armature or friction, or adds a
# payload at the hand, per configuration, while the compensation stays the nominal model's.
#
# This notebook runs the pouring task with heavier links and a full cup the model does not know
# (the `bioimp reproduce --mismatch` study, here through `bioimp.reproduce.run`), looks at how
# stiffness adapts to a growing payload, and sweeps the plant's mass scale (`model.*` sweep
# axes) against the gains to find a gain choice that holds up over the plants.
#
# `BIOIMP_SMOKE=1` runs 0.5 s of the task and tiny sweeps; at full size (5 s per run, C backend)
# it takes under a minute on a 2-core CPU.

# %%
import dataclasses
import os
import pathlib
import tempfile

import matplotlib.pyplot as plt
import numpy as np

import bioimp
from bioimp import adaptation, reproduce, sim, sweep, tasks

SMOKE = os.environ.get("BIOIMP_SMOKE") == "1"
OUT = (
    pathlib.Path(
        os.environ.get("BIOIMP_NOTEBOOK_OUT")
        or tempfile.mkdtemp(prefix="bioimp-notebooks-")
    )
    / "05_robustness"
)
BACKEND = "mujoco"
task = tasks.get("pouring")
if SMOKE:
    task = dataclasses.replace(task, duration=0.5)
model = task.model()
joints = bioimp.robots.joint_names(model)
print(
    f"bioimp {bioimp.__version__}, smoke={SMOKE}, {task.duration:g} s runs, outputs in {OUT}"
)

# %% [markdown]
# ## Heavier links and a full cup
#
# Every link 20 % heavier than the compensated model and 0.5 kg at the hand, with the published
# pouring gains: `reproduce.run(task, mismatch=...)` takes the keyword arguments of
# `sim.plant_params` (the CLI's `--mismatch mass_scale=1.2,payload_mass=0.5`).

# %%
MISMATCH = {"mass_scale": 1.2, "payload_mass": 0.5}
nominal = reproduce.run(task, backend=BACKEND)
wrong = reproduce.run(task, backend=BACKEND, mismatch=MISMATCH)
# figure.png, profile.csv, metrics.json; a rerun of the notebook replaces them
reproduce.write(wrong, OUT / "pouring_mismatch", overwrite=True)

for label, rep in (("nominal plant", nominal), ("mismatched plant", wrong)):
    m = {k: np.asarray(v) for k, v in rep.result.metrics.items()}
    print(
        f"{label:17s}: RMSE {float(m['rmse']):.4f} rad, effort {float(m['effort']):8.3f} "
        f"(N m)^2, saturation {float(m['saturation']):.3f}"
    )

# %%
t = nominal.times
fig, axs = plt.subplots(2, 2, figsize=(12, 7), sharex=True)
for rep, ls, label in ((nominal, ":", "nominal"), (wrong, "-", "mismatched")):
    tr = {k: np.asarray(v) for k, v in rep.result.traces.items()}
    for j, name in enumerate(joints):
        kw = dict(color=f"C{j}", ls=ls, lw=1.2, label=f"{name}" if ls == "-" else None)
        axs[0, 0].plot(t, tr["k"][:, j], **kw)
        axs[0, 1].plot(t, tr["u"][:, j], **kw)
        axs[1, 0].plot(t, tr["x_r"][:, j] - tr["q"][:, j], **kw)
    axs[1, 1].plot(
        t, np.abs(tr["x_r"] - tr["q"]).max(axis=1), c="k", ls=ls, label=label
    )
axs[0, 0].set_ylabel("stiffness K (N m/rad)")
axs[0, 0].set_title("stiffness (solid: mismatched plant, dotted: nominal)")
axs[0, 0].legend(ncol=4, fontsize=7)
axs[0, 1].set_ylabel("feedforward u (N m)")
axs[0, 1].set_title("feedforward torque")
axs[1, 0].set_ylabel("tracking error x_r - q (rad)")
axs[1, 0].set_title("tracking error per joint")
axs[1, 1].set_ylabel("max over joints of |x_r - q| (rad)")
axs[1, 1].set_title("worst joint's error")
axs[1, 1].legend()
for ax in axs.flat:
    ax.grid(alpha=0.3)
for ax in axs[1]:
    ax.set_xlabel("time (s)")
fig.suptitle(
    "pouring, published gains: links 20 % heavier and 0.5 kg at the hand, unknown to the model"
)
fig.tight_layout()

kw_, kn_ = np.asarray(wrong.result.traces["k"]), np.asarray(nominal.result.traces["k"])
uw_ = np.asarray(wrong.result.traces["u"])
print(
    "peak K nominal:    "
    + "  ".join(f"{j} {v:6.1f}" for j, v in zip(joints, kn_.max(0), strict=True))
)
print(
    "peak K mismatched: "
    + "  ".join(f"{j} {v:6.1f}" for j, v in zip(joints, kw_.max(0), strict=True))
)
print(
    "final K mismatched:"
    + "  ".join(f"{j} {v:6.1f}" for j, v in zip(joints, kw_[-1], strict=True))
)
print(
    "max |u| mismatched:"
    + "  ".join(
        f"{j} {v:6.2f}" for j, v in zip(joints, np.abs(uw_).max(0), strict=True)
    )
)

# %% [markdown]
# ## Stiffness against payload, in one batched call
#
# `sim.plant_params` builds a batch of plants, here five payloads from 0 to 1 kg; the published
# gains are broadcast to the same batch, and one `bioimp.simulate` call runs them all.

# %%
payloads = np.array([0.0, 0.25, 0.5, 0.75, 1.0])  # kg at the hand
batch = (len(payloads),)
plant = sim.plant_params(model, batch, payload_mass=payloads)
gains = adaptation.make(7, **task.gains, batch_shape=batch, xp=np)
every = reproduce.trace_every(task.n_steps, 1000)
res = bioimp.simulate(
    model,
    task.reference(),
    gains,
    n_steps=task.n_steps,
    backend=BACKEND,
    plant=plant,
    trace_every=every,
)
K = np.asarray(res.traces["k"])  # (payloads, samples, joints)
tp = np.arange(K.shape[1]) * every * task.dt
rm = {k: np.asarray(v) for k, v in res.metrics.items()}

fig, (ax_t, ax_p) = plt.subplots(1, 2, figsize=(12, 4.2))
s1 = joints.index("S1")
for i, mass in enumerate(payloads):
    ax_t.plot(
        tp,
        K[i, :, s1],
        color=plt.cm.viridis(i / (len(payloads) - 1)),
        label=f"{mass:g} kg",
    )
ax_t.set_xlabel("time (s)")
ax_t.set_ylabel("stiffness K of S1 (N m/rad)")
ax_t.set_title("S1's stiffness with an unknown payload")
ax_t.legend(title="payload", fontsize=8)
for j, name in enumerate(joints):
    ax_p.plot(payloads, K[:, :, j].mean(axis=1), "o-", color=f"C{j}", label=name)
ax_p.set_xlabel("payload at the hand (kg)")
ax_p.set_ylabel("time-mean stiffness K (N m/rad)")
ax_p.set_title("mean stiffness per joint against payload")
ax_p.legend(ncol=2, fontsize=8)
for ax in (ax_t, ax_p):
    ax.grid(alpha=0.3)
fig.tight_layout()
for i, mass in enumerate(payloads):
    print(
        f"payload {mass:4.2f} kg: RMSE {rm['rmse'][i]:.4f} rad, effort "
        f"{rm['effort'][i]:8.3f} (N m)^2, saturation {rm['saturation'][i]:.3f}; mean K "
        + " ".join(
            f"{j} {v:.1f}" for j, v in zip(joints, K[i].mean(axis=0), strict=True)
        )
    )

# %% [markdown]
# ## Which gains hold up over the plants? A sweep over the plant's mass scale
#
# `model.mass_scale` is a sweep axis like any gain: a grid of beta.scale (the stiffening rate)
# against the mass scale of every link, the other gains as published. A gain choice is judged by
# its worst case over the plants, once by the score and once by the tracking error alone.

# %%
num_beta, num_mass = (2, 3) if SMOKE else (6, 7)
raw = {
    "name": "pouring_plant_mass",
    "task": "pouring",
    "design": "grid",
    "seed": 0,
    "axes": {
        "beta.scale": {"range": [0.25, 4.0], "num": num_beta, "scale": "log"},
        "model.mass_scale": {"range": [0.8, 1.4], "num": num_mass},
    },
    "score": {"tracking": 1.0, "effort": 0.005},
}
if SMOKE:
    raw["duration"] = task.duration
spec = sweep.spec.from_dict(raw)
sweep_dir = OUT / "mass_sweep"
sweep.run(spec, sweep_dir, backend=BACKEND, overwrite=True, progress=False)
table = sweep.results.load(sweep_dir)

beta = table["beta.scale"].to_numpy()
mass = table["model.mass_scale"].to_numpy()
betas, masses = np.unique(beta), np.unique(mass)
grid = {  # (beta.scale, mass scale) arrays
    col: np.array(
        [
            [table[col].to_numpy()[(beta == b) & (mass == m)][0] for m in masses]
            for b in betas
        ]
    )
    for col in ("score", "rmse", "effort", "stiffness_mean.S1")
}
at_one = int(np.argmin(np.abs(masses - 1.0)))
worst_score, worst_rmse = grid["score"].max(axis=1), grid["rmse"].max(axis=1)
print(
    "beta.scale  score at mass 1  worst score  worst RMSE (rad)  worst effort ((N m)^2)"
)
for i, b in enumerate(betas):
    print(
        f"{b:10.3g}  {grid['score'][i, at_one]:14.4f}  {worst_score[i]:11.4f}  "
        f"{worst_rmse[i]:16.4f}  {grid['effort'][i].max():22.1f}"
    )
print(
    f"best at the nominal plant: beta.scale {betas[np.argmin(grid['score'][:, at_one])]:.3g}; "
    f"best worst-case score: {betas[np.argmin(worst_score)]:.3g}; "
    f"best worst-case RMSE: {betas[np.argmin(worst_rmse)]:.3g}"
)

# %%
fig, axs = plt.subplots(2, 2, figsize=(12, 8), sharex=True)
panels = (
    ("score", "score: rmse + 0.005 effort", "score", True),
    ("rmse", "tracking RMSE (rad)", "tracking error", False),
    ("effort", "effort, mean ||tau_c||^2 ((N m)^2)", "effort", True),
    (
        "stiffness_mean.S1",
        "time-mean stiffness of S1 (N m/rad)",
        "how much S1 stiffens",
        False,
    ),
)
for ax, (col, label, title, log) in zip(axs.flat, panels, strict=True):
    for i, b in enumerate(betas):
        c = plt.cm.plasma(i / max(len(betas) - 1, 1))
        ax.plot(masses, grid[col][i], "o-", color=c, label=f"{b:.2g}")
    if log:
        ax.set_yscale("log")
    ax.set_ylabel(label)
    ax.set_title(f"{title} against the plant's mass scale")
    ax.grid(alpha=0.3)
axs[0, 0].legend(title="beta.scale", fontsize=8)
for ax in axs[1]:
    ax.set_xlabel("plant mass scale (every link; the model stays at 1)")
fig.suptitle(
    "pouring: beta.scale x plant mass scale, the compensation from the nominal model"
)
fig.tight_layout()

# %% [markdown]
# ## What the plant mismatch does
#
# At full size (5 s of pouring, C backend; the README's "When the model is wrong" reports the
# first study):
#
# - With links 20 % heavier and 0.5 kg at the hand, the tracking RMSE rises from 0.040 to
#   0.070 rad and the effort from 4.2 to 148 (N m)^2, with no motor saturation. The adaptation
#   carries the unmodelled load: S1 stiffens to 138 N m/rad and stays near 133 to hold it
#   (nominal: a peak of 16, back to K_min), E0 to 32 and E1 to 60. W0 and W1 still stay at
#   K_min = 2 throughout: the payload's lever about the wrist is a few centimetres, their
#   errors stay below the |eps| of about 0.09 at which the pouring gains raise stiffness, and
#   what they adapt is the feedforward u (up to 0.36 N m on W0, 0.22 on W1).
# - With the payload alone, from 0 to 1 kg, the RMSE grows from 0.040 to 0.063 rad and the
#   effort from 4.2 to 39 (N m)^2. S1, E0 and E1 stiffen more as the payload grows (S1's
#   time-mean K from 3.6 to 54 N m/rad, E0's from 3.3 to 16, E1's from 2.1 to 11.5); S0 and the
#   wrist joints do not change.
# - Over plants from 0.8 to 1.4 times the nominal link masses, the nominal plant is the best
#   case for every gain choice, and a 20 % lighter arm costs at least as much as a 20 % heavier
#   one (the compensation then lifts too much). Most of the effort is the torque that the
#   unmodelled weight demands whatever the gains (300 to 380 (N m)^2 at 1.4 for every
#   beta.scale), so the effort-weighted score picks the same beta.scale, 0.25, on the nominal
#   plant and in the worst case. Judged by tracking alone, the robust choice is the opposite:
#   at beta.scale 4 the worst RMSE over the plants is 0.047 rad against 0.135 at 0.25, for
#   25 % more effort, with S1's mean stiffness near K_max on the heavier plants. A robust gain
#   choice depends on what the score weighs; a fit spec's `[robust]` table fits gains to the
#   mean, CVaR or worst case of such a sample of plants.
