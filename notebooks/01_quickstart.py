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
# # Quick start: from one demonstration to a compliant movement
#
# bioimp implements the two stages of Zeng et al., *Learning compliant robotic movements based
# on biomimetic motor adaptation*:
#
# 1. a discrete Dynamical Movement Primitive (DMP, Eqs. 1-6) learns the motion from one
#    demonstration;
# 2. a biomimetic controller (Eqs. 8-26) tracks the DMP's reference on the 7-joint Baxter arm at
#    2000 Hz, adapting each joint's stiffness K and feedforward torque u online.
#
# This notebook fits the DMP of the paper's pouring task (Sec. 4.1), runs the closed loop with
# the published gains and looks at the compliant profile (Eq. 15): K per joint over time and the
# tracking error.
#
# Set `BIOIMP_SMOKE=1` to run everything at a tiny size (the first 0.5 s of the task) in a few
# seconds; outputs go under `$BIOIMP_NOTEBOOK_OUT` (default: a new temporary directory).

# %%
import dataclasses
import os
import pathlib
import tempfile

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, Video, display

import bioimp
from bioimp import adaptation, dmp, figures, reproduce, tasks, video

SMOKE = os.environ.get("BIOIMP_SMOKE") == "1"
OUT = (
    pathlib.Path(
        os.environ.get("BIOIMP_NOTEBOOK_OUT")
        or tempfile.mkdtemp(prefix="bioimp-notebooks-")
    )
    / "01_quickstart"
)
DURATION = 0.5 if SMOKE else None  # s of the task to run; None: the whole 5 s
print(f"bioimp {bioimp.__version__}, smoke={SMOKE}, outputs in {OUT}")

# %% [markdown]
# ## Stage 1: a DMP learns the demonstration
#
# The built-in `pouring` task ships a synthetic human-like demonstration (minimum-jerk strokes,
# 100 Hz, resampled to the 2000 Hz control rate): a reach with every joint but W2 (0-2.5 s),
# W2's pouring rotation (2.5-4 s), then a hold. `bioimp.dmp.fit` fits one DMP per joint with a
# shared phase. The paper gives tau = 1 s, alpha_s = 1 and k = 100 but not the number of basis
# functions N; the task uses N = 300. Below, the fit is compared for three values of N.

# %%
task = tasks.get("pouring")
demo, dt = task.demonstration, task.dt  # (T, 7) rad, s
model = task.model()
joints = bioimp.robots.joint_names(model)
t_demo = np.arange(len(demo)) * dt

for n_basis in (50, 100, 300):
    params = dmp.fit(demo, dt, n_basis=n_basis, k=100.0, alpha_s=1.0, tau=1.0)
    x, _ = dmp.rollout(params, len(demo), dt)
    err = np.asarray(x) - demo  # rad
    worst = "  ".join(
        f"{j} {v:.4f}" for j, v in zip(joints, np.abs(err).max(axis=0), strict=True)
    )
    rmse = np.sqrt(np.mean(err**2))
    print(
        f"N = {n_basis:3d}: RMSE {rmse:.4f} rad; max |error| per joint (rad)  {worst}"
    )
    if n_basis == 300:
        rollout_300 = np.asarray(x)

fig, (ax_q, ax_e) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
for j, name in enumerate(joints):
    ax_q.plot(t_demo, demo[:, j], color=f"C{j}", lw=1.5, label=name)
    ax_q.plot(t_demo, rollout_300[:, j], color="k", lw=0.6, ls="--")
    ax_e.plot(t_demo, rollout_300[:, j] - demo[:, j], color=f"C{j}", lw=1)
ax_q.set_ylabel("joint angle (rad)")
ax_q.set_title("pouring demonstration (colour) and its DMP, N = 300 (dashed)")
ax_q.legend(ncol=7, fontsize=8, loc="upper left")
ax_e.set_ylabel("DMP - demonstration (rad)")
ax_e.set_xlabel("time (s)")
ax_e.set_title("fit error of the DMP rollout")
for ax in (ax_q, ax_e):
    ax.grid(alpha=0.3)
fig.tight_layout()

# %% [markdown]
# With the basis centres evenly spaced in the phase s (the paper's rule), the phase decays
# quickly for tau = 1 s, so few basis functions cover the end of a 5 s movement. The late W2
# rotation is the hardest part: its worst error falls from about 0.23 rad with N = 50 to
# 0.11 rad with N = 100 and 0.023 rad with N = 300, the task's choice (overall fit RMSE
# 0.0025 rad). The other joints are fitted to within 0.003 rad at N = 300.
#
# ## Stage 2: the closed loop with the published pouring gains
#
# `bioimp.reproduce.run` fits the task's DMP, runs the controller with the task's gains (Sec. 4.1:
# pi = 1.2, delta = 0.008, beta = 0.3 (W2 0.5), alpha = 5 (W2 8), a = 0.05, b = 10,
# K_min = 2, K_max = 200) on the MuJoCo C backend and records the compliant profile every few
# steps.

# %%
print(task.gains)
run_task = task if DURATION is None else dataclasses.replace(task, duration=DURATION)
rep = reproduce.run(run_task, backend="mujoco")
m = {k: np.asarray(v) for k, v in rep.result.metrics.items()}
print(
    f"{run_task.duration:g} s on {rep.result.backend} in {rep.wall_s:.2f} s: "
    f"tracking RMSE {float(m['rmse']):.4f} rad, max |e| {float(m['max_abs_error']):.3f} rad, "
    f"effort {float(m['effort']):.3f} (N m)^2, saturation {float(m['saturation']):.3f}, "
    f"diverged {bool(m['diverged'])}"
)
paths = reproduce.write(rep, OUT / "pouring", overwrite=True)  # a rerun replaces it
print("wrote", *paths, sep="\n  ")

# %% [markdown]
# ## The compliant profile: stiffness, error and feedforward torque per joint

# %%
tr = {k: np.asarray(v) for k, v in rep.result.traces.items()}
t = rep.times
K, u = tr["k"], tr["u"]
error = tr["x_r"] - tr["q"]  # rad

fig, axes = plt.subplots(3, 1, figsize=(9, 8.5), sharex=True)
for j, name in enumerate(joints):
    axes[0].plot(t, K[:, j], color=f"C{j}", label=name)
    axes[1].plot(t, error[:, j], color=f"C{j}")
    axes[2].plot(t, u[:, j], color=f"C{j}")
axes[0].set_ylabel("stiffness K (N m/rad)")
axes[0].set_title("pouring, published gains: stiffness adapts along the movement")
axes[0].legend(ncol=7, fontsize=8, loc="upper right")
axes[1].set_ylabel("tracking error x_r - q (rad)")
axes[1].set_title("tracking error per joint")
axes[2].set_ylabel("feedforward u (N m)")
axes[2].set_title("feedforward torque per joint")
axes[2].set_xlabel("time (s)")
for ax in axes:
    ax.grid(alpha=0.3)
fig.tight_layout()

peak = K.max(axis=0)
print(
    "peak K (N m/rad):  "
    + "  ".join(f"{j} {v:.1f}" for j, v in zip(joints, peak, strict=True))
)
print(
    "max |e| (rad):     "
    + "  ".join(
        f"{j} {v:.3f}" for j, v in zip(joints, np.abs(error).max(axis=0), strict=True)
    )
)
print(
    "K at the end:      "
    + "  ".join(f"{j} {v:.1f}" for j, v in zip(joints, K[-1], strict=True))
)

# %% [markdown]
# The same run in the layout of the paper's Figs. 3-5 (`bioimp.figures.reproduction`, the
# `figure.png` that `bioimp reproduce` writes): per joint, the reference and the measured angle,
# K and u over time.

# %%
fig = figures.reproduction(rep)

# %% [markdown]
# ## The same run as a video
#
# `bioimp.video` draws the run with MuJoCo's headless renderer (EGL; `bioimp reproduce pouring
# --out DIR --video` does the same from the command line): the arm at the measured angles, each
# link coloured by its joint's K on one scale from K_min to K_max (the bar at the bottom), a
# translucent ghost at the reference pose, and at the hand the end-point stiffness ellipsoid
# (J K^-1 J^T)^-1, whose axes grow where the adapted K makes the hand stiff. The encoder is the
# optional extra `pip install 'bioimp[video]'`. In smoke mode only the first few frames are
# rendered.

# %%
options = video.VideoOptions(width=320, height=240, max_frames=4 if SMOKE else None)
movie, strip = video.write(video.from_reproduction(rep), OUT / "pouring", options)
print("wrote", movie, strip, sep="\n  ")
display(Video(movie, embed=True, width=480))
display(Image(strip))

# %% [markdown]
# Over the whole 5 s (the notebook at full size), the tracking RMSE is 0.040 rad and the effort
# 4.2 (N m)^2, with no motor saturation. K starts at K_min = 2 N m/rad on every joint and
# rises where the error grows: S0 peaks at about 36 N m/rad around t = 1.1 s (and again at 16
# near 2.5 s), S1 and E0 at about 16, E1 at 3.3, and all of them are back at K_min by 2.8 s,
# soon after the reach ends. W2's K stays
# at K_min until the pouring rotation starts at 2.5 s and then peaks at about 14 N m/rad, as in
# the paper. W0 and W1 never leave K_min: their errors stay at or under 0.04 rad, below the
# |eps| of about 0.09 at which the pouring gains raise stiffness (beta |eps| > a / (1 + b
# |eps|)); the paper's Fig. 3 has them stiffening, which this simulation does not reproduce. At
# the end every joint is back at K_min: the controller is stiff only while and where the
# movement needs it.
#
# ## Several gain sets in one call
#
# Every field of `Gains` may carry leading batch axes; one `bioimp.simulate` call runs them all
# (vmapped on MJX, multi-threaded on the C engine). Here beta, the rate at which the error
# raises stiffness (Eq. 22), takes three values on every joint.

# %%
betas = [0.3, 1.0, 3.0]
gains = adaptation.make(7, **{**task.gains, "beta": [[b] for b in betas]})
n_steps = run_task.n_steps
batch = bioimp.simulate(
    model, task.reference(), gains, n_steps=n_steps, backend="mujoco", trace_every=10
)
bm = {k: np.asarray(v) for k, v in batch.metrics.items()}
bK = np.asarray(batch.traces["k"])  # (3, n_steps / 10, 7)
for i, b in enumerate(betas):
    print(
        f"beta = {b:3.1f}: RMSE {bm['rmse'][i]:.4f} rad, effort {bm['effort'][i]:7.3f} (N m)^2, "
        f"peak K {bK[i].max():6.1f} N m/rad"
    )

fig, (ax_k, ax_t) = plt.subplots(1, 2, figsize=(11, 4))
tb = np.arange(bK.shape[1]) * 10 * dt
for i, b in enumerate(betas):
    ax_k.plot(tb, bK[i, :, 0], label=f"beta = {b:g}")
ax_k.set_xlabel("time (s)")
ax_k.set_ylabel("stiffness K of S0 (N m/rad)")
ax_k.set_title("S0's stiffness for three values of beta")
ax_k.legend()
ax_t.plot(bm["rmse"], bm["effort"], "o-")
for i, b in enumerate(betas):
    ax_t.annotate(
        f"beta = {b:g}",
        (bm["rmse"][i], bm["effort"][i]),
        fontsize=8,
        xytext=(4, 4),
        textcoords="offset points",
    )
ax_t.set_xlabel("tracking RMSE (rad)")
ax_t.set_ylabel("effort, mean ||tau_c||^2 ((N m)^2)")
ax_t.set_title("tracking against effort")
for ax in (ax_k, ax_t):
    ax.grid(alpha=0.3)
fig.tight_layout()

# %% [markdown]
# A larger beta stiffens the arm sooner and further: over the full 5 s, beta = 0.3, 1 and 3
# give a tracking RMSE of 0.041, 0.026 and 0.015 rad for an effort of 4.2, 21 and 27 (N m)^2;
# at beta = 3 S0 reaches K_max = 200 N m/rad and even W0 and W1 stiffen (to about 40). Better
# tracking costs torque: which trade-off is best is what the sweep of `02_sweep.py` maps.
