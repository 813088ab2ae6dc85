"""Errors a user can cause, each printed as one line by the command line."""


class ModelError(ValueError):
    """A spacecraft description is malformed: names the file, the key path and the problem."""

    def __init__(self, source: str, key: str, problem: str):
        self.source, self.key, self.problem = source, key, problem
        where = f"{source}: {key}" if key else source
        super().__init__(f"{where}: {problem}")


class ToolchainError(RuntimeError):
    """The C compiler is missing or failed."""


class CompilerNotFound(ToolchainError):
    """No C compiler on this machine: a set-up problem the user fixes."""
