"""Reading recorded signals (demonstrations, force profiles) and resampling them to the control rate."""

from __future__ import annotations

import os

import numpy as np

from bioimp.errors import BioimpError


def read_table(path, what: str, columns: tuple[int, ...], names=None):
    """A (T, c) float array from a CSV (optional header row of names) or NPY file.

    Args:
      path: the file.
      what: the field name used in error messages (e.g. ``"demonstration.file"``).
      columns: allowed column counts.
      names: expected column names; a CSV header must match them in order when given.

    Returns:
      ``(values, header)``: the array and the CSV's header names (None without a header).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise BioimpError(f"{what}: no such file {path!r}")
    header = None
    if path.endswith(".npy"):
        try:
            values = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as err:
            raise BioimpError(
                f"{what}: {path!r} is not a numeric .npy file ({err})"
            ) from None
        if not isinstance(values, np.ndarray) or values.dtype.kind not in "biuf":
            kind = getattr(values, "dtype", type(values).__name__)
            raise BioimpError(
                f"{what}: {path!r} holds {kind} values; expected a numeric (samples, "
                "columns) array"
            )
    elif path.endswith(".csv"):
        values, header = _read_csv(path, what)
    else:
        raise BioimpError(f"{what}: {path!r} must be a .csv or .npy file")
    values = np.asarray(values, float)
    if values.ndim != 2 or values.shape[1] not in columns:
        allowed = " or ".join(map(str, columns))
        raise BioimpError(
            f"{what}: {path!r} has shape {values.shape}; expected (samples, {allowed}) columns"
        )
    if len(values) < 2:
        raise BioimpError(
            f"{what}: {path!r} needs at least 2 samples, has {len(values)}"
        )
    if not np.all(np.isfinite(values)):
        row, col = np.argwhere(~np.isfinite(values))[0]
        raise BioimpError(
            f"{what}: {path!r} has a non-finite value at row {row}, column {col}"
        )
    if header is not None and names is not None and list(header) != list(names):
        raise BioimpError(
            f"{what}: {path!r} columns {header} do not match the robot's joints {list(names)}"
        )
    return values, header


def _read_csv(path: str, what: str):
    """(values, header) of a comma-separated file; a ragged row or a bad cell is named."""
    try:
        with open(path, encoding="utf-8") as fh:
            lines = [(i + 1, line.strip()) for i, line in enumerate(fh)]
    except UnicodeDecodeError:
        raise BioimpError(f"{what}: {path!r} is not UTF-8 text") from None
    lines = [(n, line) for n, line in lines if line]
    if not lines:
        raise BioimpError(f"{what}: {path!r} is empty")
    header = None
    first = [c.strip() for c in lines[0][1].split(",")]
    try:
        [float(c) for c in first]
    except ValueError:
        header, lines = first, lines[1:]
    rows = []
    width = len(header) if header is not None else len(first)
    for n, line in lines:
        cells = [c.strip() for c in line.split(",")]
        if len(cells) != width:
            raise BioimpError(
                f"{what}: {path!r} line {n} has {len(cells)} cells, expected {width}"
                + (" (as the header)" if header is not None else " (as the first row)")
            )
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            bad = next(c for c in cells if not _is_float(c))
            raise BioimpError(
                f"{what}: {path!r} line {n} has a non-numeric cell {bad!r}"
            ) from None
    return np.array(rows, float).reshape(len(rows), width), header


def _is_float(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def resample(
    values: np.ndarray, rate: float, new_rate: float, smooth: bool
) -> np.ndarray:
    """Resample (T, c) samples taken at ``rate`` Hz to ``new_rate`` Hz over the same time span.

    ``smooth`` uses a not-a-knot cubic spline (demonstrations: the DMP fit differentiates twice, so
    the curve must have continuous acceleration); otherwise linear interpolation (force profiles,
    which may have steps).
    """
    if not (np.isfinite(rate) and rate > 0):
        raise BioimpError(f"rate: must be a positive sample rate in Hz, got {rate!r}")
    t = np.arange(len(values)) / rate
    n_new = int(np.floor(t[-1] * new_rate + 1e-9)) + 1
    t_new = np.arange(n_new) / new_rate
    if np.isclose(rate, new_rate):
        return np.array(values, float)
    if smooth:
        if len(values) < 2:
            raise BioimpError(
                f"a demonstration needs at least 2 samples to resample, got {len(values)}"
            )
        return _not_a_knot(np.asarray(values, float), rate, t_new)
    return np.stack([np.interp(t_new, t, col) for col in values.T], axis=1)


def _not_a_knot(y: np.ndarray, rate: float, t_new: np.ndarray) -> np.ndarray:
    """The not-a-knot cubic spline through (T, c) samples ``y`` taken at ``rate`` Hz from t = 0,
    at the times ``t_new`` (within the samples' span): ``scipy.interpolate.CubicSpline``'s
    default, to rounding (tests/test_tasks.py), written here for evenly spaced samples so that
    loading a task does not import ``scipy.interpolate`` (a heavy import at a fit's start).

    With h = 1 / rate and the second derivatives m_i at the samples, the spline is C2 where
    ``m_{i-1} + 4 m_i + m_{i+1} = 6 (y_{i+1} - 2 y_i + y_{i-1}) / h^2`` (1 <= i <= T-2), and
    not-a-knot makes its third derivative continuous at the second and the last but one
    sample, ``m_0 - 2 m_1 + m_2 = 0`` and its mirror: those rows reduce the first and last
    equations to ``6 m_1 = r_1`` and ``6 m_{T-2} = r_{T-2}``, and the rest is tridiagonal
    (the Thomas algorithm, each column at once). Three samples give their parabola and two
    their line, as SciPy's spline does."""
    n, h = len(y), 1.0 / rate
    if n == 2:
        m = np.zeros_like(y)
    else:
        r = 6.0 * (y[2:] - 2.0 * y[1:-1] + y[:-2]) / h**2  # rows 1 .. n-2
        m = np.zeros_like(y)
        if n == 3:  # one parabola: equal second derivatives
            m[:] = r[0] / 6.0
        else:
            m[1], m[-2] = r[0] / 6.0, r[-1] / 6.0
            inner = r[1:-1].copy()  # rows 2 .. n-3, unknowns m_2 .. m_{n-3}
            if len(inner):
                inner[0] -= m[1]
                inner[-1] -= m[-2]
                diag = np.full(len(inner), 4.0)
                for i in range(
                    1, len(inner)
                ):  # elimination below the unit off-diagonals
                    w = 1.0 / diag[i - 1]
                    diag[i] -= w
                    inner[i] -= w * inner[i - 1]
                inner[-1] /= diag[-1]
                for i in range(len(inner) - 2, -1, -1):
                    inner[i] = (inner[i] - inner[i + 1]) / diag[i]
                m[2:-2] = inner
            m[0] = 2.0 * m[1] - m[2]
            m[-1] = 2.0 * m[-2] - m[-3]
    k = np.clip(np.floor(t_new * rate).astype(int), 0, n - 2)
    u = (t_new - k * h)[:, None]
    y0, y1, m0, m1 = y[k], y[k + 1], m[k], m[k + 1]
    slope = (y1 - y0) / h - h * (2.0 * m0 + m1) / 6.0
    return y0 + u * (slope + u * (m0 / 2.0 + u * (m1 - m0) / (6.0 * h)))
