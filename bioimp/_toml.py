"""Reading the TOML files users write (task files, sweep specs), with errors that say which file."""

from __future__ import annotations

import os
import tomllib

from bioimp.errors import BioimpError


def read(path, field: str, what: str) -> dict:
    """The parsed table of ``path``. Errors start with ``field`` (the argument the path came in)
    and call the file ``what`` ("task file", "sweep spec")."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise BioimpError(f"{field}: no such {what} {path!r}")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise BioimpError(f"{field}: {path!r} is not valid TOML: {err}") from None
