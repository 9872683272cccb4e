"""A fit's saved loop state on disk: plain arrays and JSON in one ``.npz`` file, never a pickle.

The state `bioimp.fit.optimize.fit` hands its ``checkpoint`` callback (and takes back as
``resume``) is a dict of numpy arrays (``z``, ``best_loss``, ``best_values``), the optimiser's
state as a flat list of arrays (``opt_state``: the leaves of the optax state, which the loop
puts back on the structure of its own ``optimizer.init``), the history as a list of per-iteration
column dicts, and plain numbers and strings. Here each array is one entry of an uncompressed
``numpy.savez`` archive and the rest one JSON document (entry ``meta``); reading uses
``numpy.load(allow_pickle=False)``, so a crafted file can at worst fail to load: nothing in it is
executed. The SHA-256 over every entry detects corruption (a torn or edited file), not
authenticity: anyone who can write the file can recompute it.
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import stat
import zipfile

import numpy as np

from bioimp import provenance
from bioimp.errors import BioimpError

FORMAT = "bioimp.fit.checkpoint/1"
META = "meta"
# the dtypes a loop state holds; anything else in a file is damage, not data
_KINDS = "biuf"


class Damaged(Exception):
    """The file is not a readable checkpoint (torn, edited, or not one at all)."""


def encode(state: dict, identity: dict) -> bytes:
    """The ``.npz`` bytes of ``state``, tagged with ``identity`` (JSON values: the spec's hash,
    the precision)."""
    arrays, plain = {}, {}
    for key, value in state.items():
        if key == "opt_state":
            leaves = [np.asarray(leaf) for leaf in value]
            arrays.update({f"opt_state.{i}": leaf for i, leaf in enumerate(leaves)})
            plain["opt_state_leaves"] = len(leaves)
        elif key == "history":
            columns = list(value[0]) if value else []
            for name in columns:
                arrays[f"history.{name}"] = np.stack(
                    [np.asarray(r[name]) for r in value]
                )
            plain["history"] = {"columns": columns, "rows": len(value)}
        elif key == "frozen":  # {start: iteration}: JSON keys are strings
            plain["frozen"] = [[int(s), int(i)] for s, i in value.items()]
        elif isinstance(value, np.ndarray):
            arrays[key] = value
        else:
            plain[key] = value
    meta = {"format": FORMAT, "identity": identity, "state": plain}
    meta["sha256"] = _digest(meta, arrays)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays, **{META: np.frombuffer(_json(meta).encode(), np.uint8)})
    return buffer.getvalue()


def decode(data: bytes) -> tuple[dict, dict]:
    """``(state, identity)`` of `encode`'s bytes.

    Raises:
      Damaged: the bytes are not such a file, or its checksum does not match.
    """
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
        meta = json.loads(arrays.pop(META).tobytes().decode("utf-8"))
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise Damaged("not a bioimp fit checkpoint")
        if meta.pop("sha256", None) != _digest(meta, arrays):
            raise Damaged("checksum")
        bad = [n for n, a in arrays.items() if a.dtype.kind not in _KINDS]
        if bad:
            raise Damaged(f"unexpected data in {bad[0]}")
        plain = dict(meta["state"])
        state = {k: v for k, v in arrays.items() if "." not in k}
        if "opt_state_leaves" in plain:
            n = plain.pop("opt_state_leaves")
            state["opt_state"] = [arrays[f"opt_state.{i}"] for i in range(n)]
        if "history" in plain:
            shape = plain.pop("history")
            columns = {c: arrays[f"history.{c}"] for c in shape["columns"]}
            state["history"] = [
                {c: columns[c][i] for c in shape["columns"]}
                for i in range(shape["rows"])
            ]
        if "frozen" in plain:
            state["frozen"] = {int(s): int(i) for s, i in plain.pop("frozen")}
        state.update(plain)
        return state, meta["identity"]
    except Damaged:
        raise
    except (
        OSError,
        ValueError,
        KeyError,
        TypeError,
        IndexError,
        AttributeError,
        EOFError,
        MemoryError,
        zipfile.BadZipFile,
        UnicodeDecodeError,
    ) as err:
        raise Damaged(f"{type(err).__name__}: {err}") from None


def write(path: str, state: dict, identity: dict) -> None:
    """`encode` ``state`` into ``path`` atomically (`bioimp.provenance.write_bytes`)."""
    provenance.write_bytes(path, encode(state, identity))


def read(path: str) -> tuple[dict, dict]:
    """`decode` the file at ``path`` (opened without following a symbolic link).

    Raises:
      Damaged: as `decode`, or the path is a link or not a regular file.
      BioimpError: the file cannot be opened for another reason (permissions).
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise Damaged("a symbolic link") from None
        raise BioimpError(f"out: cannot read {path} ({err.strerror})") from None
    with os.fdopen(fd, "rb") as fh:
        if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
            raise Damaged("not a regular file")
        return decode(fh.read())


def check_state(state: dict, n_starts: int, n_params: int) -> None:
    """Raise `Damaged` unless ``state``'s arrays have the shapes of a fit of ``n_starts`` starts
    of ``n_params`` parameters (a checkpoint of the same spec always has)."""
    want = {
        "z": (n_starts, n_params),
        "best_loss": (n_starts,),
        "best_values": (n_starts, n_params),
    }
    for key, shape in want.items():
        if key not in state or np.shape(state[key]) != shape:
            raise Damaged(f"{key} is not of shape {shape}")
    for row in state.get("history", []):
        if any(np.shape(v) != (n_starts,) for v in row.values()):
            raise Damaged("a history row of the wrong length")


def _json(meta: dict) -> str:
    return json.dumps(meta, sort_keys=True, default=_plain)


def _plain(value):
    """numpy scalars as Python numbers (a loop state's counters and losses)."""
    return np.asarray(value).item()


def _digest(meta: dict, arrays: dict) -> str:
    digest = hashlib.sha256(_json(meta).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()
