"""Tasks: the paper's three experiments built in, and user tasks from TOML files.

    >>> task = bioimp.tasks.get("pouring")          # or a path to a task file
    >>> model, reference = task.model(), task.reference()
    >>> bioimp.simulate(model, reference, task.make_gains(), n_steps=task.n_steps,
    ...                 force=task.wrench())

See `Task` for what a task holds, `bioimp.tasks._file` for the task-file format.
"""

from __future__ import annotations

import importlib
import os

from bioimp import _checks
from bioimp.errors import BioimpError
from bioimp.tasks._catalog import CATALOG

__all__ = [
    "DMPSettings",
    "Payload",
    "Task",
    "describe",
    "from_file",
    "get",
    "names",
    "saw_force",
]
# loaded on first use (PEP 562): listing the tasks needs none of them
_LAZY = {
    "DMPSettings": ("_task", "DMPSettings"),
    "Payload": ("_task", "Payload"),
    "Task": ("_task", "Task"),
    "saw_force": ("_builtin", "saw_force"),
    "from_file": ("_file", "load"),
}


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'bioimp.tasks' has no attribute {name!r}")
    module, attr = _LAZY[name]
    return getattr(importlib.import_module(f"bioimp.tasks.{module}"), attr)


def names() -> tuple[str, ...]:
    """The built-in tasks."""
    return tuple(CATALOG)


def describe(name: str) -> tuple[float, str]:
    """A built-in task's duration (s) and description, without building it."""
    _checks.choice(name, CATALOG, "task")
    return CATALOG[name]


def get(name_or_path):
    """A built-in task by name (a `Task`), or a user task from a TOML file path."""
    if not isinstance(name_or_path, str | os.PathLike):
        raise BioimpError(
            f"task: a built-in task's name ({', '.join(CATALOG)}) or a task file's path, "
            f"got {name_or_path!r}"
        )
    key = os.fspath(name_or_path)
    if key in CATALOG:
        from bioimp.tasks._builtin import BUILTIN

        return BUILTIN[key]()
    if key.endswith(".toml") or os.path.exists(key):
        from bioimp.tasks._file import load

        return load(key)
    raise BioimpError(
        f"task: {key!r} is neither a built-in task ({', '.join(CATALOG)}) nor a task file"
    )
