"""Reading recorded signals (demonstrations, force profiles) and resampling them to the control rate."""

from __future__ import annotations

import os

import numpy as np
from scipy.interpolate import CubicSpline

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
        except ValueError as err:
            raise BioimpError(
                f"{what}: {path!r} is not a numeric .npy file ({err})"
            ) from None
    elif path.endswith(".csv"):
        with open(path) as fh:
            first = fh.readline()
        cells = [c.strip() for c in first.split(",")]
        try:
            [float(c) for c in cells]
        except ValueError:
            header = cells
        try:
            values = np.loadtxt(
                path, delimiter=",", skiprows=1 if header else 0, ndmin=2, dtype=float
            )
        except ValueError as err:
            raise BioimpError(
                f"{what}: {path!r} has a non-numeric cell ({err})"
            ) from None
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
        return CubicSpline(t, values, axis=0)(t_new)
    return np.stack([np.interp(t_new, t, col) for col in values.T], axis=1)
