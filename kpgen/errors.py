"""User-facing errors: the CLI prints them as one line and exits non-zero, never a traceback."""


class KpgenError(Exception):
    """A problem the user can fix; the message says what it is."""


class InputError(KpgenError):
    """Bad user input; the message names the file (when there is one) and the problem."""

    def __init__(self, problem: str, path=None):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


class SetupError(KpgenError):
    """The machine lacks something kpgen needs (a GL platform, a system library)."""
