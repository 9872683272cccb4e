"""The fit's optimisers: any optax transformation by name, its numeric arguments checked against
their meaning, and an optional learning-rate schedule checked over the whole run
(`make_optimizer`)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bioimp.errors import BioimpError

# The meaning of optax's common arguments, as (lowest, highest, whether each end is allowed):
# outside it an optimiser still runs but does something else (a negative adam eps flips the
# step's sign where the second moment is small, b1 >= 1 never forgets a gradient).
_ARGUMENT_RANGES = {
    "learning_rate": (0.0, math.inf, False, False),
    "b1": (0.0, 1.0, True, False),
    "b2": (0.0, 1.0, True, False),
    "b3": (0.0, 1.0, True, False),
    "decay": (0.0, 1.0, True, False),
    "momentum": (0.0, 1.0, True, False),
    "eps": (0.0, math.inf, True, False),
    "eps_root": (0.0, math.inf, True, False),
    "weight_decay": (0.0, math.inf, True, False),
    "initial_accumulator_value": (0.0, math.inf, True, False),
}


def _check_argument(name: str, key: str, value, where: str = "optimizer") -> None:
    """A number of the optimiser's is finite and, for `_ARGUMENT_RANGES`, in its range."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return  # strings, flags, callables: optax's own checks
    if not math.isfinite(value):
        raise BioimpError(f"{where}.{key}: must be finite, got {value!r}")
    if key not in _ARGUMENT_RANGES:
        return
    lo, hi, lo_ok, hi_ok = _ARGUMENT_RANGES[key]
    inside = (value > lo or (lo_ok and value == lo)) and (
        value < hi or (hi_ok and value == hi)
    )
    if not inside:
        low = f"{'[' if lo_ok else '('}{lo:g}"
        high = f"{hi:g}{']' if hi_ok else ')'}" if math.isfinite(hi) else "inf)"
        raise BioimpError(
            f"{where}.{key}: {name}'s {key} must be in {low}, {high}, got {value!r}"
        )


def _schedule_steps(schedule, iterations: int | None):
    """The schedule's learning rate at every step of a run of ``iterations`` (or at a few
    steps up to 10,000 where the run's length is unknown), as (steps, rates)."""
    steps = (
        np.arange(iterations)
        if iterations is not None
        else np.array([0, 1, 10, 100, 1000, 10000])
    )
    try:
        rates = np.asarray(schedule(jnp.asarray(steps)), float)
        if rates.shape != steps.shape:
            raise ValueError("not one rate per step")
    except (TypeError, ValueError):  # a schedule that takes one step at a time
        rates = np.array([float(schedule(int(step))) for step in steps])
    return steps, rates


def make_optimizer(
    name: str = "adam",
    args: dict | None = None,
    schedule=None,
    iterations: int | None = None,
):
    """An optax transformation by name, e.g. ``("adam", {"learning_rate": 0.1})``; ``schedule``
    (``{"name": "cosine_decay_schedule", "init_value": 0.1, "decay_steps": 100}``) replaces the
    learning rate by an optax schedule.

    Numbers are checked against their meaning where optax has a common one (`_ARGUMENT_RANGES`:
    a learning rate > 0, moment decays in [0, 1), eps and weight decay >= 0), and the schedule's
    rate against >= 0 at every one of the run's ``iterations`` steps (None: at steps 0 to
    10,000 by decades).

    Raises:
      BioimpError: an unknown optimiser or schedule, arguments it does not take, or a value
        outside its meaning.
    """
    args = dict(args or {})
    if schedule is not None:
        if not isinstance(schedule, dict):
            raise BioimpError(
                "optimizer.schedule: must be a table such as { name = "
                f'"cosine_decay_schedule", init_value = 0.1, decay_steps = 100 }}, got {schedule!r}'
            )
        if "learning_rate" in args:  # the schedule would replace it unsaid
            raise BioimpError(
                "optimizer: give learning_rate or schedule, not both (the schedule sets the "
                "rate at every step)"
            )
        schedule = dict(schedule)
        kind = schedule.pop("name", None)
        fn = getattr(optax, str(kind), None) if kind else None
        if not (callable(fn) and str(kind).endswith("schedule")):
            raise BioimpError(
                f"optimizer.schedule.name: {kind!r} is not an optax schedule (e.g. "
                "cosine_decay_schedule, linear_schedule, warmup_cosine_decay_schedule)"
            )
        for key, value in schedule.items():
            _check_argument(str(kind), key, value, "optimizer.schedule")
        try:
            rate = fn(**schedule)
            steps, rates = _schedule_steps(rate, iterations)
        except (TypeError, ValueError) as err:
            raise BioimpError(f"optimizer.schedule: {err}") from None
        bad = np.flatnonzero(~(rates >= 0))
        if bad.size:
            raise BioimpError(
                f"optimizer.schedule: its learning rate is {rates[bad[0]]:g} at step "
                f"{steps[bad[0]]}; it must be >= 0 at every step of the run (a negative one "
                "ascends)"
            )
        args["learning_rate"] = rate
    fn = getattr(optax, str(name), None)
    if not callable(fn) or str(name).startswith("_"):
        raise BioimpError(
            f"optimizer.name: {name!r} is not an optax optimiser (e.g. adam, adamw, sgd; "
            "those that need a line search, such as lbfgs, are not supported)"
        )
    try:
        opt = fn(**args)
    except (TypeError, ValueError) as err:
        raise BioimpError(f"optimizer: {name}: {err}") from None
    if not isinstance(opt, optax.GradientTransformation):
        raise BioimpError(f"optimizer.name: optax.{name} is not an optimiser")
    for key, value in args.items():  # the ones it takes, against their meaning
        _check_argument(str(name), key, value)
    z = jax.ShapeDtypeStruct((1,), jnp.float32)
    try:  # the loop gives each update the gradient and the parameters, nothing else; traced
        # abstractly, so loading a spec runs nothing on the device
        jax.eval_shape(lambda z: opt.update(z, opt.init(z), z), z)
    except TypeError as err:
        # a line search's value function, which the loop does not pass
        if "required keyword-only argument" in str(err):
            raise BioimpError(
                f"optimizer.name: optax.{name} needs more than the gradient and the "
                f"parameters ({err}); use a first-order optimiser such as adam, adamw or sgd"
            ) from None
        raise BioimpError(f"optimizer: {name}: {err}") from None
    return opt
