"""Errors that are the user's to fix (bad config, bad arguments, bad input files).

The CLI prints them as one line and exits with `exit_code`; no traceback.
"""
from __future__ import annotations


class UserError(Exception):
    """A mistake in what the user gave us; `str(err)` is the one-line message."""

    exit_code: int = 1

    def __init__(self, message: str, exit_code: int | None = None) -> None:
        super().__init__(message)
        if exit_code is not None:
            self.exit_code = exit_code


class ConfigError(UserError):
    """A robot YAML that does not validate: message names file, key path and problem."""

    exit_code = 2
