"""Sweep specs: a TOML file naming the task, the fixed gains, the axes, the design and the score.

    name = "quickstart"
    task = "pouring"               # built-in task or a task file (relative to this spec)
    design = "sobol"               # grid | random | sobol | lhs
    samples = 256                  # random / sobol / lhs (grid: the product of the axes)
    seed = 0
    duration = 3.0                 # optional: run the task for this long (s)
    chunk_size = 64                # optional: configurations per compiled call (default: auto)
    backend = "mujoco"             # optional: mjx | mujoco (the CLI's --backend wins)

    [fixed]                        # gain overrides for every configuration (any `Gains` field)
    a = 0.05

    [axes]                         # what varies; each axis: values = [...], or range = [lo, hi]
    pi = { range = [1.0, 1.5] }                        # with num = N for grids, scale = "log"
    "beta.W2" = { range = [0.1, 2.0], scale = "log" }  # one joint of a per-joint gain
    "alpha.scale" = { values = [0.5, 1.0, 2.0] }       # a factor on the task's per-joint vector
    "task.force_scale" = { range = [0.5, 1.5] }        # a task condition

    [score]                        # score = tracking * rmse + effort * effort (lower is better)
    tracking = 1.0
    effort = 0.001

Axis names: a gain field (`pi`, `delta`, `a`, `b`, `gamma`, `mu`; per joint `alpha`, `beta`, `k_min`,
`k_max`, `k_init`, `u_init` -- all joints at once, or `beta.W2` for one joint, or `beta.scale` for a
factor on the base vector) or a task condition: `task.goal_offset` (rad, added to every joint's
DMP goal; `task.goal_offset.E1` for one joint), `task.tau` (the DMP's temporal constant; the run
lasts the task's duration times the largest tau / task tau in the design), `task.force_scale` (a
factor on the task's external force), `task.payload_mass` (kg at the end effector).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os

from bioimp import _toml, adaptation
from bioimp.errors import BioimpError

DESIGNS = ("grid", "random", "sobol", "lhs")
SCALES = ("linear", "log")
BACKENDS = ("mjx", "mujoco")
SCALAR_GAINS = ("pi", "delta", "a", "b", "gamma", "mu")
JOINT_GAINS = ("alpha", "beta", "k_min", "k_max", "k_init", "u_init")
CONDITIONS = ("goal_offset", "tau", "force_scale", "payload_mass")
TOP_KEYS = {
    "name",
    "task",
    "design",
    "samples",
    "seed",
    "duration",
    "chunk_size",
    "backend",
    "fixed",
    "axes",
    "score",
}
AXIS_KEYS = {"values", "range", "num", "scale"}


@dataclasses.dataclass(frozen=True)
class Axis:
    """One swept quantity. ``target`` is a gain field or a task condition; ``joint`` a joint name
    (None: all joints); ``scale_base`` True for ``<gain>.scale`` (a factor on the base value)."""

    name: str
    kind: str  # "gain" | "condition"
    target: str
    joint: str | None
    scale_base: bool
    values: tuple[float, ...] | None
    range: tuple[float, float] | None
    num: int | None
    scale: str

    def to_json(self) -> dict:
        return {
            k: getattr(self, k) for k in ("name", "values", "range", "num", "scale")
        }


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    name: str
    task: str  # built-in name or absolute task-file path
    design: str
    samples: int | None
    seed: int
    duration: float | None
    chunk_size: int | None
    backend: str | None
    fixed: dict
    axes: tuple[Axis, ...]
    score: dict
    source: str = ""

    def to_json(self) -> dict:
        """The resolved spec as plain JSON (what the hash is taken of)."""
        return {
            "name": self.name,
            "task": self.task,
            "design": self.design,
            "samples": self.samples,
            "seed": self.seed,
            "duration": self.duration,
            "chunk_size": self.chunk_size,
            "fixed": self.fixed,
            "axes": [a.to_json() for a in self.axes],
            "score": self.score,
        }

    def hash(self, backend: str) -> str:
        """SHA-256 of the resolved spec, the backend and bioimp's version: what makes two runs'
        chunks exchangeable (a new bioimp release may compute other numbers)."""
        from bioimp import __version__

        blob = json.dumps(
            {**self.to_json(), "backend": backend, "bioimp": __version__},
            sort_keys=True,
        ).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def _num(value, where: str, integer: bool = False):
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise BioimpError(f"{where}: must be a number, got {value!r}")
    if integer and int(value) != value:
        raise BioimpError(f"{where}: must be an integer, got {value!r}")
    return int(value) if integer else float(value)


def parse_axis(name: str, table, joint_names) -> Axis:
    where = f"axes.{name}"
    if not isinstance(table, dict):
        raise BioimpError(f"{where}: must be a table such as {{ range = [lo, hi] }}")
    extra = sorted(set(table) - AXIS_KEYS)
    if extra:
        raise BioimpError(
            f"{where}: unknown key(s) {', '.join(extra)}; allowed: {', '.join(sorted(AXIS_KEYS))}"
        )
    parts = name.split(".")
    joint, scale_base = None, False
    if parts[0] == "task":
        kind = "condition"
        if len(parts) < 2 or parts[1] not in CONDITIONS:
            raise BioimpError(
                f"{where}: unknown task condition; one of "
                + ", ".join(f"task.{c}" for c in CONDITIONS)
            )
        target = parts[1]
        if len(parts) == 3 and target == "goal_offset":
            joint = parts[2]
        elif len(parts) != 2:
            raise BioimpError(
                f"{where}: only task.goal_offset takes a joint (task.goal_offset.W2)"
            )
    else:
        kind = "gain"
        target = parts[0]
        if target not in SCALAR_GAINS + JOINT_GAINS:
            raise BioimpError(
                f"{where}: {target!r} is not a gain; one of "
                f"{', '.join(SCALAR_GAINS + JOINT_GAINS)} or task.<condition>"
            )
        if len(parts) == 2:
            if parts[1] == "scale":
                scale_base = True
            elif target in JOINT_GAINS:
                joint = parts[1]
            else:
                raise BioimpError(
                    f"{where}: {target} is a scalar gain; only {target}.scale can qualify it"
                )
        elif len(parts) > 2:
            raise BioimpError(f"{where}: too many parts; e.g. beta.W2 or beta.scale")
    if joint is not None and joint not in joint_names:
        raise BioimpError(
            f"{where}: unknown joint {joint!r}; the robot's joints are {', '.join(joint_names)}"
        )
    scale = table.get("scale", "linear")
    if scale not in SCALES:
        raise BioimpError(f"{where}.scale: {scale!r} is not one of {', '.join(SCALES)}")
    values = rng = num = None
    if ("values" in table) == ("range" in table):
        raise BioimpError(
            f"{where}: give exactly one of values = [...] or range = [lo, hi]"
        )
    if "values" in table:
        if not isinstance(table["values"], list) or not table["values"]:
            raise BioimpError(f"{where}.values: must be a non-empty list of numbers")
        values = tuple(_num(v, f"{where}.values") for v in table["values"])
        if scale == "log" and min(values) <= 0:
            raise BioimpError(f"{where}.values: a log axis needs positive values")
    else:
        r = table["range"]
        if not isinstance(r, list) or len(r) != 2:
            raise BioimpError(f"{where}.range: must be [lo, hi]")
        lo, hi = (_num(v, f"{where}.range") for v in r)
        if not lo < hi:
            raise BioimpError(f"{where}.range: needs lo < hi, got [{lo}, {hi}]")
        if scale == "log" and lo <= 0:
            raise BioimpError(f"{where}.range: a log axis needs lo > 0, got {lo}")
        rng = (lo, hi)
        if "num" in table:
            num = _num(table["num"], f"{where}.num", integer=True)
            if num < 2:
                raise BioimpError(f"{where}.num: must be >= 2, got {num}")
    return Axis(name, kind, target, joint, scale_base, values, rng, num, scale)


def load(path) -> SweepSpec:
    """Read and check a sweep spec; raises `BioimpError` naming the field for anything wrong."""
    path = os.fspath(path)
    raw = _toml.read(path, "spec", "sweep spec")
    return from_dict(raw, base_dir=os.path.dirname(os.path.abspath(path)), source=path)


def from_dict(raw: dict, base_dir: str = ".", source: str = "") -> SweepSpec:
    from bioimp import robots, tasks

    extra = sorted(set(raw) - TOP_KEYS)
    if extra:
        raise BioimpError(
            f"spec: unknown key(s) {', '.join(extra)}; allowed: {', '.join(sorted(TOP_KEYS))}"
        )
    if "task" not in raw:
        raise BioimpError(
            f"task: required, a built-in task ({', '.join(tasks.names())}) or a task file"
        )
    task_name = raw["task"]
    if not isinstance(task_name, str):
        raise BioimpError(f"task: must be a string, got {task_name!r}")
    if task_name not in tasks.names():
        task_name = os.path.abspath(os.path.join(base_dir, task_name))
    task = tasks.get(task_name)
    joint_names = robots.joint_names(task.model())

    design = raw.get("design", "grid")
    if design not in DESIGNS:
        raise BioimpError(f"design: {design!r} is not one of {', '.join(DESIGNS)}")
    samples = raw.get("samples")
    if design == "grid":
        if samples is not None:
            raise BioimpError(
                "samples: a grid's size is the product of its axes; drop it"
            )
    else:
        if samples is None:
            raise BioimpError(f"samples: required for a {design} design")
        samples = _num(samples, "samples", integer=True)
        if samples < 1:
            raise BioimpError(f"samples: must be >= 1, got {samples}")
    seed = _num(raw.get("seed", 0), "seed", integer=True)
    duration = raw.get("duration")
    if duration is not None:
        duration = _num(duration, "duration")
        if not duration > 0:
            raise BioimpError(f"duration: must be positive (s), got {duration}")
    chunk = raw.get("chunk_size")
    if chunk is not None:
        chunk = _num(chunk, "chunk_size", integer=True)
        if chunk < 1:
            raise BioimpError(f"chunk_size: must be >= 1, got {chunk}")
    backend = raw.get("backend")
    if backend is not None and backend not in BACKENDS:
        raise BioimpError(f"backend: {backend!r} is not one of {', '.join(BACKENDS)}")

    fixed = raw.get("fixed", {})
    if not isinstance(fixed, dict):
        raise BioimpError("fixed: must be a [fixed] table of gain values")
    unknown = sorted(set(fixed) - set(SCALAR_GAINS + JOINT_GAINS))
    if unknown:
        raise BioimpError(
            f"fixed: unknown gain(s) {', '.join(unknown)}; one of "
            f"{', '.join(SCALAR_GAINS + JOINT_GAINS)}"
        )
    adaptation.make(
        len(joint_names), **{**task.gains, **fixed}
    )  # named range/shape errors

    axes_raw = raw.get("axes", {})
    if not isinstance(axes_raw, dict) or not axes_raw:
        raise BioimpError(
            "axes: at least one axis is needed, e.g. pi = { range = [1, 1.5] }"
        )
    axes = tuple(parse_axis(n, t, joint_names) for n, t in axes_raw.items())
    if design == "grid":
        for a in axes:
            if a.values is None and a.num is None:
                raise BioimpError(
                    f"axes.{a.name}: a grid axis needs values = [...] or range with num = N"
                )
    has_dmp = task.demonstration is not None
    for a in axes:
        if a.kind == "condition" and a.target in ("goal_offset", "tau") and not has_dmp:
            raise BioimpError(
                f"axes.{a.name}: task {task.name!r} holds a fixed posture; goal and tau "
                "apply to DMP tasks"
            )
        if a.kind == "condition" and a.target == "force_scale" and task.force is None:
            raise BioimpError(
                f"axes.{a.name}: task {task.name!r} has no external force"
            )

    score = {"tracking": 1.0, "effort": 0.0, **raw.get("score", {})}
    extra = sorted(set(score) - {"tracking", "effort"})
    if extra:
        raise BioimpError(
            f"score: unknown key(s) {', '.join(extra)}; allowed: effort, tracking"
        )
    score = {k: _num(v, f"score.{k}") for k, v in score.items()}
    if min(score.values()) < 0 or max(score.values()) == 0:
        raise BioimpError("score: weights must be >= 0 and not all zero")
    name = raw.get("name") or (
        os.path.splitext(os.path.basename(source))[0] if source else "sweep"
    )
    return SweepSpec(
        name=str(name),
        task=task_name,
        design=design,
        samples=samples,
        seed=seed,
        duration=duration,
        chunk_size=chunk,
        backend=backend,
        fixed={k: _plain(v) for k, v in fixed.items()},
        axes=axes,
        score=score,
        source=os.path.abspath(source) if source else "",
    )


def _plain(value):
    if isinstance(value, list):
        return [float(v) for v in value]
    return float(value)
