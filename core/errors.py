"""Errors users see: one line, naming the file and line or the config key."""
from __future__ import annotations


class SublayerError(ValueError):
    """Bad input. The message is one line that names where the problem is."""


class GcodeError(SublayerError):
    def __init__(self, name: str, line: int | None, message: str) -> None:
        where = f"{name}:{line}" if line is not None else name
        super().__init__(f"{where}: {message}")
        self.name, self.line = name, line


class ConfigError(SublayerError):
    def __init__(self, key: str, message: str, source: str = "config") -> None:
        super().__init__(f"{source}: {key}: {message}")
        self.key = key
