"""The one exception type bioimp raises for bad user input, and how a long run is stopped.

Every message names the offending field and what is allowed, so that the CLI can print it as is.
"""

_stop_requested = False


class BioimpError(ValueError):
    """Bad input to a bioimp function or command: a field, its value and what is allowed."""


class Interrupted(KeyboardInterrupt):
    """A long run stopped by Ctrl-C or SIGTERM after recording what it finished; the message
    says what is kept and how to go on."""


def request_stop(signum=None, frame=None):
    """The CLI's SIGINT and SIGTERM handler: raise KeyboardInterrupt, and remember the request.
    A signal that lands while Python runs a callback whose exceptions it ignores (JAX's garbage
    collector callback) loses that exception; `check_stop` raises it again."""
    global _stop_requested
    _stop_requested = True
    raise KeyboardInterrupt


def check_stop() -> None:
    """Raise KeyboardInterrupt if a stop was requested: called between a long run's chunks and
    iterations, where stopping loses nothing."""
    if _stop_requested:
        raise KeyboardInterrupt


def ignore_lost_interrupts(previous):
    """A `sys.unraisablehook` that drops the KeyboardInterrupt of a stop Python could not
    raise (`request_stop` ran inside a callback whose exceptions Python ignores, such as JAX's
    garbage collector callback) instead of printing its traceback: the stop is recorded, and
    `check_stop` raises it at the run's next stopping point, whose one line says what is kept.
    Anything else goes to ``previous``."""

    def hook(unraisable):
        if isinstance(unraisable.exc_value, KeyboardInterrupt) and _stop_requested:
            return
        previous(unraisable)

    return hook


def clear_stop() -> None:
    global _stop_requested
    _stop_requested = False
