"""The one exception type for bad user input; the CLI prints it as ``file:line: problem`` and exits 2."""


class InputError(Exception):
    """Malformed or unusable input. ``str(err)`` is the one-line message the CLI prints."""

    def __init__(self, path, line: int | None, problem: str):
        self.path = str(path)
        self.line = line
        self.problem = problem
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {problem}")
