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


def clear_stop() -> None:
    global _stop_requested
    _stop_requested = False
