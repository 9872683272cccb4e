"""One measurement of the benchmark: `Row`, what every kind of row holds, and its JSON form.

Every row names the ``backend`` it timed, its ``mode`` (``forward``, ``gradient``, ``parity``,
``profile-forward``, ``fit``, ...), the ``batch`` and ``steps`` it ran and the extra
`bioimp.simulate` ``options``. A timed row adds ``compile_s`` (the first call minus a warm
one), ``run_s`` and ``steps_per_s`` (configuration-steps per second: batch x steps / run_s);
what a kind of measurement adds besides (memory, kernels, errors, profiles) is its ``extra``.
Results files, the suite's log and `bioimp.bench.report` read rows as `Row.as_dict` writes
them.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Row:
    """One benchmark measurement.

    Attributes:
      backend: what was timed (``"mjx"``, ``"chain"``, ``"mujoco"``, ``"naive"``, ...).
      mode: the kind of measurement.
      batch: configurations (or starts, for the fit rows).
      steps: control steps.
      options: the extra `bioimp.simulate` options (or the fit's settings).
      compile_s: seconds of compile, None where nothing was compiled or timed.
      run_s: seconds of one warm run (the median of the timed ones), None where not run.
      steps_per_s: ``batch * steps / run_s``, None where it means nothing (not run, or a row
        whose ``steps`` are not the work it times).
      extra: the measurement's own fields, after the common ones.
    """

    backend: str
    mode: str
    batch: int
    steps: int
    options: dict = dataclasses.field(default_factory=dict)
    compile_s: float | None = None
    run_s: float | None = None
    steps_per_s: float | None = None
    extra: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def timed(
        cls,
        backend: str,
        mode: str,
        batch: int,
        steps: int,
        run_s: float,
        compile_s: float = 0.0,
        options: dict | None = None,
        **extra,
    ) -> Row:
        """A row of a timed run: its rate from ``run_s``."""
        return cls(
            backend,
            mode,
            batch,
            steps,
            dict(options or {}),
            compile_s,
            run_s,
            batch * steps / run_s,
            extra,
        )

    def with_extra(self, **extra) -> Row:
        """This row with ``extra`` added after its own fields."""
        return dataclasses.replace(self, extra={**self.extra, **extra})

    def as_dict(self) -> dict:
        """The row as results files hold it: the common fields (those measured), then
        ``extra``."""
        out = dict(
            backend=self.backend,
            mode=self.mode,
            batch=self.batch,
            steps=self.steps,
            options=dict(self.options),
        )
        for name in ("compile_s", "run_s", "steps_per_s"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        common = {f.name for f in dataclasses.fields(self)} - {"extra"}
        clash = sorted(common & set(self.extra))
        if clash:
            raise ValueError(f"extra: {clash} are common fields of a row")
        return {**out, **self.extra}
