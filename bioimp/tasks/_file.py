"""User-defined tasks from a TOML task file.

    name = "my_reach"              # optional; default: the file's stem
    description = "..."            # optional
    robot = "baxter_left"          # a built-in robot or an MJCF path (relative to this file)
    duration = 3.0                 # s; default: the demonstration's length
    control_rate = 2000.0          # Hz; default 2000 (Sec. 4)

    [demonstration]                # either a demonstration ...
    file = "demo.csv"              # CSV (optional header of joint names) or .npy; (T, n) rad
    rate = 100.0                   # its sample rate, Hz; resampled to the control rate

    [reference]                    # ... or a fixed posture (zero reference velocity)
    posture = [0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0]

    [dmp]                          # optional: n_basis, k, alpha_s, tau
    [force]                        # optional: file (T, 3) N or (T, 6) N, N m, world frame; rate
    [payload]                      # optional: mass (kg), release (s), ramp (s)

    [gains]                        # base = one of the paper's sets, then any field of Gains
    base = "pouring"
    beta = 0.4

Paths are relative to the task file. Every error names the field it is about.
"""

from __future__ import annotations

import math
import os

import numpy as np

from bioimp import _checks, _toml, adaptation, robots
from bioimp.errors import BioimpError
from bioimp.tasks._signals import read_table, resample
from bioimp.tasks._task import DEFAULT_RATE_HZ, DMPSettings, Payload, Task

TOP_KEYS = {
    "name",
    "description",
    "robot",
    "duration",
    "control_rate",
    "demonstration",
    "reference",
    "dmp",
    "force",
    "payload",
    "gains",
}
SECTION_KEYS = {
    "demonstration": {"file", "rate"},
    "reference": {"posture"},
    "dmp": {"n_basis", "k", "alpha_s", "tau"},
    "force": {"file", "rate"},
    "payload": {"mass", "release", "ramp"},
}
REQUIRED_GAINS = ("pi", "delta", "alpha", "beta", "a", "b", "k_min", "k_max")
GAIN_KEYS = {f.name for f in adaptation.Gains.__dataclass_fields__.values()} | {"base"}
SECTION_KEYS["gains"] = GAIN_KEYS


def _unknown(where: str, keys, allowed) -> None:
    extra = sorted(set(keys) - set(allowed))
    if extra:
        raise BioimpError(
            f"{where}: unknown key(s) {', '.join(extra)}; allowed: {', '.join(sorted(allowed))}"
        )


def _number(table: dict, key: str, where: str, default=None, positive=False):
    """A finite number (``positive``: > 0) of ``table``, else ``default``, else an error."""
    if key not in table:
        if default is None:
            raise BioimpError(f"{where}.{key}: required")
        return default
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise BioimpError(f"{where}.{key}: must be a number, got {value!r}")
    if not math.isfinite(value) or (positive and not value > 0):
        rule = "a finite number > 0" if positive else "finite"
        raise BioimpError(f"{where}.{key}: must be {rule}, got {value!r}")
    return float(value)


def _path(base_dir: str, value, where: str) -> str:
    if not isinstance(value, str):
        raise BioimpError(f"{where}: must be a file path string, got {value!r}")
    return value if os.path.isabs(value) else os.path.join(base_dir, value)


def load(path) -> Task:
    """Read a task file (see the module docstring) into a `Task`, checking it against its robot."""
    path = os.fspath(path)
    spec = _toml.read(path, "task", "task file")
    base = os.path.dirname(os.path.abspath(path))
    _unknown("task", spec, TOP_KEYS)
    for section, keys in SECTION_KEYS.items():
        if section in spec:
            if not isinstance(spec[section], dict):
                raise BioimpError(f"{section}: must be a [{section}] table")
            _unknown(section, spec[section], keys)

    robot = spec.get("robot", "baxter_left")
    if robot not in robots.BUILTIN:
        robot = _path(base, robot, "robot")
    model = robots.load(robot)
    names = robots.joint_names(model)
    rate = _number(spec, "control_rate", "task", DEFAULT_RATE_HZ, positive=True)

    inputs = [("task file", os.path.abspath(path))]
    demo = posture = None
    if ("demonstration" in spec) == ("reference" in spec):
        raise BioimpError(
            "task: give exactly one of [demonstration] (file, rate) or [reference] (posture)"
        )
    if "demonstration" in spec:
        d = spec["demonstration"]
        if "file" not in d:
            raise BioimpError("demonstration.file: required")
        demo_file = _path(base, d["file"], "demonstration.file")
        inputs.append(("demonstration", os.path.abspath(demo_file)))
        values, _ = read_table(
            demo_file,
            "demonstration.file",
            (model.nu,),
            names,
        )
        demo = resample(
            values,
            _number(d, "rate", "demonstration", positive=True),
            rate,
            smooth=True,
        )
        default_duration = (len(demo) - 1) / rate
    else:
        posture = spec["reference"].get("posture", [])
        if not isinstance(posture, list) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in posture
        ):
            raise BioimpError(
                f"reference.posture: must be a list of {model.nu} angles (rad), got "
                f"{posture!r}"
            )
        posture = np.asarray(posture, float)
        if posture.shape != (model.nu,):
            raise BioimpError(
                f"reference.posture: needs {model.nu} angles ({', '.join(names)}), "
                f"got {posture.size}"
            )
        default_duration = None
    if "duration" not in spec and default_duration is None:
        raise BioimpError("task.duration: required with a fixed posture")
    duration = _number(spec, "duration", "task", default_duration, positive=True)
    n_steps = round(duration * rate)
    if n_steps < 1:
        raise BioimpError(
            f"task.duration: {duration:g} s is shorter than one control step at {rate:g} Hz"
        )
    from bioimp._checks import check_steps

    check_steps(n_steps, f"task.duration: {duration:g} s at {rate:g} Hz is")

    force = None
    if "force" in spec:
        f = spec["force"]
        if "file" not in f:
            raise BioimpError("force.file: required")
        force_file = _path(base, f["file"], "force.file")
        inputs.append(("force", os.path.abspath(force_file)))
        values, _ = read_table(force_file, "force.file", (3, 6))
        values = resample(
            values, _number(f, "rate", "force", positive=True), rate, smooth=False
        )
        if len(values) < n_steps:
            raise BioimpError(
                f"force.file: covers {(len(values) - 1) / rate:.3f} s, shorter than the "
                f"task's duration {duration:g} s"
            )
        if values.shape[1] == 3:
            values = np.concatenate([values, np.zeros_like(values)], axis=1)
        force = values[:n_steps]

    payload = None
    if "payload" in spec:
        p = spec["payload"]
        payload = Payload(
            mass=_number(p, "mass", "payload"),
            release=_number(p, "release", "payload") if "release" in p else None,
            ramp=_number(p, "ramp", "payload", 0.1),
        )

    gains = dict(spec.get("gains", {}))  # a table of known keys (checked above)
    base_set = gains.pop("base", None)
    if base_set is not None:
        _checks.choice(base_set, adaptation.PAPER_GAINS, "gains.base")
        gains = {**adaptation.PAPER_GAINS[base_set], **gains}

    task = Task(
        name=str(spec.get("name", os.path.splitext(os.path.basename(path))[0])),
        description=str(spec.get("description", "")),
        robot=robot,
        duration=duration,
        control_rate=rate,
        demonstration=demo,
        posture=posture,
        dmp=DMPSettings(**spec.get("dmp", {})),
        force=force,
        payload=payload,
        gains=gains,
        source=os.path.abspath(path),
        inputs=tuple(inputs),
    )
    task.model()  # joint count and limits against the robot
    missing = [k for k in REQUIRED_GAINS if k not in gains]
    if missing:
        raise BioimpError(
            f"gains: missing {', '.join(missing)}; give them in [gains] or start from "
            f"gains.base = one of {', '.join(adaptation.PAPER_GAINS)}"
        )
    adaptation.make(model.nu, **gains)  # validates shapes and ranges, naming the field
    return task
