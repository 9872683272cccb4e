"""Tasks: the paper's three experiments built in, and user tasks from TOML files.

    >>> task = bioimp.tasks.get("pouring")          # or a path to a task file
    >>> model, reference = task.model(), task.reference()
    >>> bioimp.simulate(model, reference, task.make_gains(), n_steps=task.n_steps,
    ...                 force=task.wrench())

See `Task` for what a task holds, `bioimp.tasks._file` for the task-file format.
"""

from __future__ import annotations

import os

from bioimp.errors import BioimpError
from bioimp.tasks._builtin import BUILTIN, saw_force
from bioimp.tasks._file import load as from_file
from bioimp.tasks._task import DMPSettings, Payload, Task

__all__ = ["DMPSettings", "Payload", "Task", "from_file", "get", "names", "saw_force"]


def names() -> tuple[str, ...]:
    """The built-in tasks."""
    return tuple(BUILTIN)


def get(name_or_path) -> Task:
    """A built-in task by name, or a user task from a TOML file path."""
    key = os.fspath(name_or_path)
    if key in BUILTIN:
        return BUILTIN[key]()
    if key.endswith(".toml") or os.path.exists(key):
        return from_file(key)
    raise BioimpError(
        f"task: {key!r} is neither a built-in task ({', '.join(BUILTIN)}) nor a task file"
    )
