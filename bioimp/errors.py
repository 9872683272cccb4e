"""The one exception type bioimp raises for bad user input.

Every message names the offending field and what is allowed, so that the CLI can print it as is.
"""


class BioimpError(ValueError):
    """Bad input to a bioimp function or command: a field, its value and what is allowed."""


class Interrupted(KeyboardInterrupt):
    """A long run stopped by Ctrl-C or SIGTERM after recording what it finished; the message
    says what is kept and how to go on."""
