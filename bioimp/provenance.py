"""What every output records next to its numbers: versions, device, and atomic file writing.

A result is reproducible only with the spec, seed, package versions and device that made it, so
`bench`, `reproduce` and `sweep` all write `environment()` beside their data; and none of them
leaves a half-written file behind (`write_json`, `write_text` replace the target at once).
"""

from __future__ import annotations

import json
import os
import platform
from importlib import metadata

from bioimp import _xla

PACKAGES = (
    "bioimp",
    "jax",
    "jaxlib",
    "mujoco",
    "mujoco-mjx",
    "numpy",
    "numba",
    "scipy",
    "optax",
    "pyarrow",
    "SALib",
)


def versions() -> dict:
    """Python and the installed versions of the packages results depend on (None if absent)."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def environment() -> dict:
    """JAX backend, precision (float64 under JAX_ENABLE_X64) and device, CPU count, XLA flags
    and `versions()`."""
    import jax

    dev = jax.devices()[0]
    return {
        "jax_backend": jax.default_backend(),
        "jax_precision": _xla.jax_precision(),
        "device": getattr(dev, "device_kind", dev.platform),
        "n_devices": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "versions": versions(),
    }


def write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder, flushed to disk
    and renamed, so readers see the old file or the whole new one, never half of it."""
    import tempfile

    path = os.fspath(path)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{os.path.basename(path)}.",
        suffix=".tmp",
        dir=os.path.dirname(path) or ".",
    )
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # as open() would make it, not mkstemp's 0600
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (`write_bytes`)."""
    write_bytes(path, text.encode("utf-8"))


def write_json(path, obj) -> None:
    write_text(path, json.dumps(obj, indent=2, default=_jsonable) + "\n")


def _jsonable(value):
    """numpy / jax scalars and arrays as plain JSON values."""
    import numpy as np

    arr = np.asarray(value)
    return arr.item() if arr.ndim == 0 else arr.tolist()


def file_sha256(path) -> str:
    """SHA-256 of a file's bytes, hex."""
    import hashlib

    digest = hashlib.sha256()
    with open(os.fspath(path), "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
