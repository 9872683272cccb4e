"""Sensitivity specs: a sweep spec whose design is a sensitivity method's samples.

    name = "pouring_morris"
    task = "pouring"
    duration = 1.0                 # optional, as in a sweep spec; so are seed, chunk_size, backend
    method = "morris"              # morris | sobol (`bioimp.sensitivity.methods`) | dgsm
                                   # (`bioimp.sensitivity.dgsm`: autodiff through a JAX backend) | local
                                   # (`bioimp.sensitivity.local`: elasticities at the nominal point)
    metrics = ["rmse", "effort", "score"]   # default: rmse, effort, max_abs_error, score
    max_diverged = 0.0             # the fraction of samples a metric may lose (`bioimp.sensitivity`)

    [fixed]                        # as a sweep's
    [axes]                         # as a sweep's, each a range: { range = [lo, hi], scale = "log" }
    pi = { range = [0.8, 1.6] }
    "beta.scale" = { range = [0.25, 4.0], scale = "log" }

    [morris]                       # trajectories (default 10), levels (4), bootstrap (1000)
    trajectories = 20
    [sobol]                        # base_samples (a power of 2, default 64), second_order (false),
    base_samples = 128             # bootstrap (100)
    [dgsm]                         # base_samples (a power of 2, default 64), bootstrap (100)

    [score]                        # as a sweep's: the "score" metric

Besides the method's samples, every sampled study evaluates 1 + 2 D one-at-a-time points: the
nominal point, then each parameter alone at the low and the high end of its range (the tornado
chart, `oat_unit`). The nominal point is the task's own value of a gain (1 for a ``.scale``
factor) and of a plant parameter (mass scale 1, no payload, no friction, the model's damping and
armature), clipped into the range; where there is none (a task condition, a per-joint gain named
for all joints whose joints differ), the range's midpoint in its scale.

Everything a sweep spec holds is checked as a sweep checks it (the same messages, the same
parameter names); the samples are evaluated as a sweep's configurations are (chunked, vmapped,
sharded, one verified Parquet file per chunk, resumable).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bioimp import _checks, _xla
from bioimp import _fields as fields
from bioimp import metrics as loop_metrics
from bioimp.errors import BioimpError
from bioimp.sensitivity import methods
from bioimp.sweep import design
from bioimp.sweep import spec as sweep_spec
from bioimp.sweep.spec import JAX_BACKENDS

OWN_KEYS = {"method", "metrics", "max_diverged", "morris", "sobol", "dgsm"}
METHODS = methods.METHODS + ("local",)
DEFAULT_METRICS = ("rmse", "effort", "max_abs_error", "score")
METRICS = tuple(loop_metrics.SCALAR_METRICS) + ("score",)
DEFAULTS = {
    "morris": {"trajectories": 10, "levels": 4, "bootstrap": 1000},
    "sobol": {"base_samples": 64, "second_order": False, "bootstrap": 100},
    "dgsm": {"base_samples": 64, "bootstrap": 100},
}


@dataclasses.dataclass(frozen=True)
class SensitivitySpec:
    method: str
    settings: dict
    metrics: tuple
    max_diverged: float
    unit: np.ndarray = dataclasses.field(
        compare=False, repr=False
    )  # (N, D) unit samples
    sweep: sweep_spec.SweepSpec = dataclasses.field(compare=False, repr=False)
    oat_unit: np.ndarray = dataclasses.field(
        default=None, compare=False, repr=False
    )  # (1 + 2 D, D): the nominal point, then each parameter at its low and high end
    text: str = ""

    @property
    def names(self) -> list[str]:
        return [a.name for a in self.sweep.axes]

    def to_json(self) -> dict:
        return {
            "method": self.method,
            "settings": self.settings,
            "metrics": list(self.metrics),
            "max_diverged": self.max_diverged,
            "samples": int(len(self.unit)),
            "sweep": self.sweep.to_json(),
        }

    def hash(self, backend: str | None = None) -> str:
        """SHA-256 (16 hex digits) of the study's identity: the resolved spec, its inputs, the
        backend that evaluates it (``backend``, else the spec's, else ``"default"``) and, for an
        JAX backend's study in float64 (``JAX_ENABLE_X64``), the precision: two studies whose
        results may differ never share it."""
        backend = backend or self.sweep.backend or "default"
        precision = _xla.mjx_precision() if backend in JAX_BACKENDS else None
        return fields.digest(
            fields.identity(
                self.to_json(), self.sweep.inputs, backend=backend, precision=precision
            )
        )


def load(path) -> SensitivitySpec:
    """Read and check a sensitivity spec; raises `BioimpError` naming the field."""
    return fields.load(path, "sensitivity spec", from_dict)


def from_dict(raw: dict, base_dir: str = ".", source: str = "") -> SensitivitySpec:
    for key in ("design", "samples"):
        if key in raw:
            raise BioimpError(
                f"{key}: a sensitivity spec's samples come from its method; drop it"
            )
    _checks.known_keys(raw, (sweep_spec.TOP_KEYS - {"design", "samples"}) | OWN_KEYS)
    method = fields.string(raw, "method", None, METHODS)
    if method is None:
        raise BioimpError(f"method: required, one of {', '.join(METHODS)}")
    for other in set(methods.METHODS) - {method}:
        if other in raw:
            raise BioimpError(
                f"{other}: settings of another method; this spec's is {method}"
            )
    settings = (
        {}
        if method == "local"
        else _settings(method, fields.table(raw, method, "x = 1"))
    )
    wanted = raw.get("metrics", list(DEFAULT_METRICS))
    if (
        not isinstance(wanted, list)
        or not wanted
        or not all(isinstance(m, str) for m in wanted)
    ):
        raise BioimpError(
            'metrics: must be a non-empty list of names, e.g. ["rmse", "effort"]'
        )
    unknown = [m for m in wanted if m not in METRICS]
    if unknown:
        raise BioimpError(
            f"metrics: unknown {', '.join(unknown)}; one of {', '.join(METRICS)}"
        )
    repeated = sorted({m for m in wanted if wanted.count(m) > 1})
    if repeated:
        raise BioimpError(
            f"metrics: {', '.join(repeated)} given more than once; list each metric once"
        )
    max_diverged = _checks.number(raw.get("max_diverged", 0.0), "max_diverged")
    if not 0 <= max_diverged < 1:
        raise BioimpError(
            f"max_diverged: must be a fraction in [0, 1), got {max_diverged:g}"
        )
    axes_raw = raw.get("axes", {})
    if isinstance(axes_raw, dict):
        for name, table in axes_raw.items():
            if isinstance(table, dict) and "range" not in table:
                raise BioimpError(
                    f"axes.{name}: a sensitivity parameter needs range = [lo, hi]"
                )
            if isinstance(table, dict) and "num" in table:
                raise BioimpError(
                    f"axes.{name}.num: the method chooses the points in the range; drop num"
                )
    d = len(axes_raw) if isinstance(axes_raw, dict) else 0
    n = (
        1
        if method == "local"
        else methods.n_samples(method, settings, max(d, 1)) + 1 + 2 * d
    )
    if n > sweep_spec.MAX_CONFIGS:
        size = {"morris": "trajectories"}.get(method, "base_samples")
        raise BioimpError(
            f"{method}.{size}: the study would run {n:,} simulations, more than the "
            f"{sweep_spec.MAX_CONFIGS:,} one study may hold (its samples are kept in memory "
            f"and on disk); lower {method}.{size}"
        )
    if method != "local":
        _check_bootstrap(method, settings)
    sweep_raw = {k: v for k, v in raw.items() if k not in OWN_KEYS}
    sweep = sweep_spec.from_dict(
        {**sweep_raw, "design": "random", "samples": n}, base_dir, source
    )
    if method == "sobol" and len(sweep.axes) < 2:
        raise BioimpError("axes: Sobol indices need at least two parameters")
    if method == "dgsm":
        from bioimp.sensitivity import dgsm

        dgsm.check_params(sweep.axes)
    if method in ("dgsm", "local") and sweep.backend not in (None, *JAX_BACKENDS):
        what = {"local": "elasticities", "dgsm": "DGSM's derivatives"}[method]
        raise BioimpError(
            f"backend: {what} come from autodiff through a JAX backend; "
            f"{sweep.backend!r} cannot give them (use {' or '.join(map(repr, JAX_BACKENDS))} "
            "or leave it out)"
        )
    names = [a.name for a in sweep.axes]
    if method == "local":  # no samples: one forward-mode run at the nominal point
        from bioimp.sensitivity import local

        local.check_nominal(sweep)
        return SensitivitySpec(
            method=method,
            settings=settings,
            metrics=tuple(wanted),
            max_diverged=float(max_diverged),
            unit=np.zeros((0, len(names))),
            sweep=sweep,
        )
    unit = np.asarray(methods.sample(method, names, settings, sweep.seed), float)
    oat = oat_points(sweep)
    both = np.concatenate([unit, oat])
    points = {
        a.name: design.from_unit(a, np.clip(both[:, i], 0.0, 1.0))
        for i, a in enumerate(sweep.axes)
    }
    extra = ()
    if method == "dgsm":  # the derivative columns the samples' rows carry
        from bioimp.sensitivity import dgsm

        extra = tuple(dgsm.column(m, n) for m in wanted for n in names)
    sweep = dataclasses.replace(
        sweep, design="points", samples=len(both), points=points, extra_columns=extra
    )
    return SensitivitySpec(
        method=method,
        settings=settings,
        metrics=tuple(wanted),
        max_diverged=float(max_diverged),
        unit=unit,
        oat_unit=oat,
        sweep=sweep,
        text=sweep.text,
    )


def _to_unit(axis, value: float) -> float:
    lo, hi = axis.range
    if axis.scale == "log":
        u = (np.log(value) - np.log(lo)) / (np.log(hi) - np.log(lo))
    else:
        u = (value - lo) / (hi - lo)
    return float(np.clip(u, 0.0, 1.0))


def nominal_unit(sweep) -> np.ndarray:
    """(D,) the nominal point in the unit cube (the module doc says which value each takes)."""
    from bioimp import adaptation, robots

    task = sweep.loaded_task
    model = task.model()
    joints = robots.joint_names(model)
    gains = adaptation.make(len(joints), **{**task.gains, **sweep.fixed}, xp=np)
    neutral = {"mass_scale": 1.0, "payload_mass": 0.0, "friction": 0.0}
    joint_fields = {"damping": model.dof_damping, "armature": model.dof_armature}
    out = np.full(len(sweep.axes), 0.5)
    for i, axis in enumerate(sweep.axes):
        p = axis.param
        value = None
        if p.kind == "gain":
            value = 1.0 if p.factor else np.asarray(getattr(gains, p.target), float)
        elif p.kind == "model":
            value = neutral.get(p.target)
            if value is None:
                value = np.asarray(joint_fields[p.target], float)
        if value is None or axis.range is None:
            continue
        value = np.asarray(value, float)
        if value.ndim:
            if p.joint is not None and p.joint in joints:
                value = value[joints.index(p.joint)]
            elif np.allclose(value, value.flat[0]):
                value = value.flat[0]
            else:
                continue
        if axis.scale == "log" and not float(value) > 0:
            continue
        out[i] = _to_unit(axis, float(value))
    return out


def oat_points(sweep) -> np.ndarray:
    """(1 + 2 D, D): the nominal point, then parameter i at 0 and at 1 in turn."""
    nominal = nominal_unit(sweep)
    rows = [nominal]
    for i in range(len(nominal)):
        for end in (0.0, 1.0):
            row = nominal.copy()
            row[i] = end
            rows.append(row)
    return np.asarray(rows)


BOOTSTRAP_BYTES_PER_VALUE = 16
BOOTSTRAP_MAX_BYTES = 2**30  # a laptop's share: the intervals settle long before this


def _settings(method: str, given: dict) -> dict:
    out = dict(DEFAULTS[method])
    extra = sorted(set(given) - set(out))
    if extra:
        raise BioimpError(
            f"{method}: unknown key(s) {', '.join(extra)}; allowed: {', '.join(sorted(out))}"
        )
    for key, value in given.items():
        where = f"{method}.{key}"
        if key == "second_order":
            if not isinstance(value, bool):
                raise BioimpError(f"{where}: must be true or false, got {value!r}")
            out[key] = value
            continue
        out[key] = _checks.number(value, where, integer=True)
    if method == "morris":
        if out["trajectories"] < 2:
            raise BioimpError("morris.trajectories: must be >= 2")
        if out["levels"] < 2 or out["levels"] % 2:
            raise BioimpError("morris.levels: must be an even number >= 2")
    else:
        b = out["base_samples"]
        if b < 2 or b & (b - 1):
            raise BioimpError(
                f"{method}.base_samples: must be a power of 2 (Sobol' sequences), got {b}"
            )
    if out["bootstrap"] < 2:  # an interval needs the spread of at least two resamples
        raise BioimpError(f"{method}.bootstrap: must be >= 2, got {out['bootstrap']}")
    return out


def _check_bootstrap(method: str, settings: dict) -> None:
    """The estimators draw every resample at once: bootstrap x (the samples resampled) indices
    and values, `BOOTSTRAP_BYTES_PER_VALUE` each per parameter, bounded by
    `BOOTSTRAP_MAX_BYTES`."""
    resampled = (
        settings["trajectories"] if method == "morris" else settings["base_samples"]
    )
    need = BOOTSTRAP_BYTES_PER_VALUE * settings["bootstrap"] * resampled
    if need > BOOTSTRAP_MAX_BYTES:
        most = BOOTSTRAP_MAX_BYTES // (BOOTSTRAP_BYTES_PER_VALUE * resampled)
        raise BioimpError(
            f"{method}.bootstrap: {settings['bootstrap']:,} resamples of {resampled:,} "
            f"samples hold {need / 2**30:,.1f} GiB at once per parameter; at most {most:,} "
            f"here ({BOOTSTRAP_MAX_BYTES / 2**30:g} GiB)"
        )
