"""The errors gyroid raises on purpose. Each is a `GyroidError`; the CLI prints ``str(err)`` and exits 2.

- `InputError`: a file (or a line or key in it) that cannot be used: ``path[:line]: problem``.
- `OptionError`: an argument of a library call that is out of range or meaningless. It names the
  Python keyword (``latitude_deg``), never a command-line flag; the CLI maps the keyword to its flag
  (``--latitude-deg``) through `OptionError.option`.

The numerical core raises only these (and plain `ValueError` for programming errors), so a
notebook user sees the same one-line messages as the command line, without the flags.
"""


class GyroidError(Exception):
    """Base class: a problem with what gyroid was given, stated in one line by ``str(err)``."""


class InputError(GyroidError):
    """Malformed or unusable input file. ``str(err)`` is ``path:line: problem`` (line omitted if unknown)."""

    def __init__(self, path, line: int | None, problem: str):
        self.path = str(path)
        self.line = line
        self.problem = problem
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {problem}")


class OptionError(GyroidError):
    """A library argument that cannot be used. ``option`` is the keyword name (e.g. ``"latitude_deg"``)."""

    def __init__(self, option: str, problem: str):
        self.option = option
        self.problem = problem
        super().__init__(f"{option}: {problem}")

    def with_flag(self, flag: str) -> str:
        """The message with the command-line flag in place of the keyword."""
        return f"{flag}: {self.problem}"
