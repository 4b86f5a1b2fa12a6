"""Errors a user can act on: the CLI prints them without a traceback and exits 2."""


class ArmcapError(Exception):
    """A problem with the user's input (a file, a key, a flag); the message says where."""

    exit_code = 2


class ConfigError(ArmcapError):
    """A config file that does not validate; ``problems`` lists every one, each with its key path
    (one problem: one line; more: a count, then one line each)."""

    def __init__(self, path, problems):
        self.path = str(path)
        self.problems = list(problems)
        if len(self.problems) == 1:
            super().__init__(f"{self.path}: {self.problems[0]}")
            return
        lines = "\n".join(f"  {self.path}: {p}" for p in self.problems)
        super().__init__(f"{self.path}: {len(self.problems)} problems in the config\n{lines}")


class DataError(ArmcapError):
    """A dump or data file that cannot be read as it stands (names the file and the line or block)."""
