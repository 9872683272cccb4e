"""Reading the TOML files users write (task files, sweep specs), with errors that say which file."""

from __future__ import annotations

import os
import tomllib

from bioimp.errors import BioimpError


def read_text(path, field: str, what: str) -> str:
    """The text of ``path``: an existing UTF-8 file. Errors start with ``field`` (the argument the
    path came in) and call the file ``what`` ("task file", "sweep spec")."""
    path = os.fspath(path)
    if os.path.isdir(path):
        noun = what if what.endswith("file") else f"{what} file"
        raise BioimpError(f"{field}: {path!r} is a directory, not a {noun}")
    if not os.path.isfile(path):
        raise BioimpError(f"{field}: no such {what} {path!r}")
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as err:
        raise BioimpError(f"{field}: cannot read {path!r}: {err.strerror}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise BioimpError(
            f"{field}: {path!r} is not UTF-8 text (byte {err.start}); TOML files are UTF-8"
        ) from None


def parse(text: str, path, field: str) -> dict:
    """The table of TOML ``text`` read from ``path``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise BioimpError(
            f"{field}: {os.fspath(path)!r} is not valid TOML: {err}"
        ) from None


def read(path, field: str, what: str) -> dict:
    """The parsed table of ``path`` (see `read_text`)."""
    return parse(read_text(path, field, what), path, field)
