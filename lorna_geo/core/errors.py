"""Error types. A :class:`LornaError` is a user error: the CLI prints its message on one
line and exits with status 2. Anything else escaping a command is an internal error (1)."""

from __future__ import annotations


class LornaError(Exception):
    """A problem with the user's input (file, option, configuration), not with our code."""


class ConfigError(LornaError):
    """A configuration file or mapping does not match the config schema.

    ``key`` is the dotted key path (``map.n_layers``) of the offending entry.
    """

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        super().__init__(f"config key '{key}': {message}" if key else f"config: {message}")


class DatasetError(LornaError):
    """A dataset does not follow the contract of DESIGN §4.

    ``path`` names the offending file, ``field`` the column, key or item within it.
    """

    def __init__(self, path: object, message: str, field: str | None = None) -> None:
        self.path = str(path)
        self.field = field
        where = f"{self.path}" + (f" [{field}]" if field else "")
        super().__init__(f"{where}: {message}")
