"""The console's error family."""


class ConsoleError(Exception):
    """The console cannot start (port taken, bad bind address); one line for the user."""
