"""The static settings of a closed-loop run (`SimOptions`) and their allowed values."""

from __future__ import annotations

import dataclasses

from bioimp import _checks, adaptation
from bioimp.errors import BioimpError

COMPENSATIONS = ("bias", "gravity", "none")
JOINT_LIMITS = ("off", "on")
STATIC_INDEXING = ("auto", "slices", "gathers")
DAMPING_SOLVES = ("unrolled", "mjx")
KERNELS = ("auto", "xla", "pallas", "pallas-jvp")
# Steps per `jax.checkpoint`ed block of the JAX backends' scan under reverse mode: each step alone stores
# the loop state every step and recomputes each step without stacking its residuals (the fastest
# gradient measured, within the memory goal; BENCHMARKS.md).
DEFAULT_CHECKPOINT_EVERY = 1
DEFAULT_MAX_QVEL = 50.0  # rad/s; far beyond Baxter's 1.5-4 rad/s joint speed limits


@dataclasses.dataclass(frozen=True)
class SimOptions:
    """Static settings of a closed-loop run (hashable: one compilation per distinct value).

    Attributes:
      n_steps: control steps (= physics steps; the model's timestep is the control period).
      compensation: dynamics compensation added to tau_c: ``"bias"`` (MuJoCo's qfrc_bias, gravity +
        Coriolis/centrifugal at the current state; the default, as the paper assumes the arm
        dynamics known, Sec. 3.2), ``"gravity"`` (gravity only) or ``"none"``.
      law: ``"biomimetic"`` or ``"original"`` (`bioimp.adaptation`).
      trace_every: record the compliant profile (Eq. 15) every this many steps; None for no traces.
      max_qvel: |q_dot| bound, rad/s, beyond which a run counts as diverged.
      dmp_scheme: integration scheme of a DMP reference (`bioimp.dmp.step`).
      joint_limits: ``"off"`` (default) simulates without the model's joint-limit constraints and
        flags any run whose joints leave their range (metric ``out_of_range``); ``"on"`` keeps them,
        so MJX runs MuJoCo's iterative constraint solver, whose while-loop `jax.grad` cannot
        differentiate (the chain backend refuses it: it simulates no constraints). The paper's movements stay inside the limits, where both agree exactly.
      checkpoint_every: JAX backends, without traces: run the scan in `jax.checkpoint`ed blocks of this
        many steps (a tuple nests blocks, outer to inner), so `jax.grad` stores the loop state once
        per block instead of every step's residuals; None stores all. A block of 1 stores the
        state every step and recomputes each step alone, without stacking its residuals (see
        `bioimp.sim._remat.checkpointed_scan`). Forward values unchanged.
      unroll: JAX backends: steps per iteration of the compiled loop (`jax.lax.scan`'s ``unroll``).
      static_indexing: MJX only (no effect on the chain backend): how MJX's static tree indexing is traced (`_mjx_static_index`):
        ``"slices"``, ``"gathers"`` (MJX's own) or ``"auto"`` (slices unless JAX's default backend
        is the CPU). The same values either way.
      damping_solve: MJX only (no effect on the chain backend): Euler's implicit-damping solve ``"unrolled"`` here for small arms
        (`bioimp.sim._linalg`) or MJX's own (``"mjx"``). The same values to rounding.
      truncate_every: JAX backends: truncated backpropagation through time. Every this many steps
        the loop state (the arm's position and velocity, the law's K and u) passes through
        `jax.lax.stop_gradient`, so a gain's derivative only follows its effect on the state
        over the last ``truncate_every`` steps or fewer; the metrics still sum every step. None
        (default) differentiates the whole run. The values are unchanged; the gradient is
        biased: it leaves out how a gain's earlier effect on K, u and the arm's state carries
        on beyond the window (measured in BENCHMARKS.md against the full gradient). It bounds
        how far sensitivities compound over long horizons; it saves no compute or memory
        (reverse mode still runs every step).
      kernel: the chain backend's loop: ``"xla"`` the `lax.scan` of the XLA-fused step
        (every call; reverse and forward mode), ``"pallas"`` Pallas kernels that run every
        step of a block of configurations with their state in the GPU's registers
        (`bioimp.sim._chain_kernel`: values and reverse-mode derivatives, `jax.grad` and
        `jax.vjp`, under `jax.jit` too; `jax.jvp` through them is an error, named where
        `jax.jvp` is applied to `bioimp.simulate` directly; no traces, one reference for the
        batch; on a CPU, Pallas's interpreter), ``"pallas-jvp"`` the same kernels with a
        forward-mode rule instead (values and `jax.jvp`, vmapped over tangents too: a tangent
        kernel carries the gains' and plants' tangents beside the state; reverse mode through
        them is JAX's error), or ``"auto"`` (default): ``"pallas"`` on a
        GPU for a call they run that JAX does not trace (a sweep's chunk, a study's
        evaluation), else ``"xla"`` (JAX's tracers do not tell `jax.grad` from `jax.jvp`;
        `bioimp.fit` asks for ``"pallas"`` itself for its reverse-mode gradient on a GPU and
        for ``"pallas-jvp"`` for its forward-mode one).
        The values and gradients agree to float rounding. No effect on the other backends
        (which refuse ``"pallas"`` and ``"pallas-jvp"``).
    """

    n_steps: int
    compensation: str = "bias"
    law: str = "biomimetic"
    trace_every: int | None = None
    max_qvel: float = DEFAULT_MAX_QVEL
    dmp_scheme: str = "euler"
    joint_limits: str = "off"
    checkpoint_every: int | tuple[int, ...] | None = DEFAULT_CHECKPOINT_EVERY
    unroll: int = 1
    static_indexing: str = "auto"
    damping_solve: str = "unrolled"
    truncate_every: int | None = None
    kernel: str = "auto"

    def __post_init__(self):
        if int(self.unroll) != self.unroll or self.unroll < 1:
            raise BioimpError(
                f"unroll: must be a positive integer, got {self.unroll!r}"
            )
        if int(self.n_steps) != self.n_steps or self.n_steps < 1:
            raise BioimpError(
                f"n_steps: must be a positive integer, got {self.n_steps!r}"
            )
        _checks.choice(self.compensation, COMPENSATIONS, "compensation")
        _checks.choice(self.law, adaptation.LAWS, "law")
        if self.trace_every is not None:
            every = self.trace_every
            if int(every) != every or every < 1 or self.n_steps % every:
                raise BioimpError(
                    f"trace_every: must be a positive divisor of n_steps={self.n_steps}, "
                    f"got {every!r}"
                )
        _checks.choice(self.joint_limits, JOINT_LIMITS, "joint_limits")
        every = self.checkpoint_every
        sizes = (every,) if isinstance(every, int) else (every or ())
        if not isinstance(sizes, tuple) or any(
            not isinstance(k, int) or k < 1 for k in sizes
        ):
            raise BioimpError(
                "checkpoint_every: must be None, a positive integer or a tuple of them "
                f"(outer to inner), got {every!r}"
            )
        _checks.choice(self.static_indexing, STATIC_INDEXING, "static_indexing")
        _checks.choice(self.damping_solve, DAMPING_SOLVES, "damping_solve")
        every = self.truncate_every
        if every is not None and (
            isinstance(every, bool) or not isinstance(every, int) or every < 1
        ):
            raise BioimpError(
                f"truncate_every: must be None or a positive integer, got {every!r}"
            )
        _checks.choice(self.kernel, KERNELS, "kernel")
        if not self.max_qvel > 0:
            raise BioimpError(f"max_qvel: must be positive, got {self.max_qvel!r}")
