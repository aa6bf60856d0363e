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


def num(x: float, decimals: int | None = None) -> str:
    """A number as a message echoes it, in bounded width: `decimals` fixed (else %g) while |x| < 1e9,
    %.6g beyond (1e308 is `1e+308`, not 309 digits); integers of up to 12 digits exactly."""
    if isinstance(x, int) and not isinstance(x, bool):
        if abs(x) < 10**12:
            return str(x)
        try:
            return f"{float(x):.6g}"
        except OverflowError:   # past a float: its order of magnitude
            return f"{'-' if x < 0 else ''}1e+{int(abs(x).bit_length() * 0.30103)} (about)"
    v = float(x)
    if decimals is None or not abs(v) < 1e9:
        return f"{v:.6g}"
    return f"{v:.{decimals}f}"


def text(s: object, width: int = 40) -> str:
    """A user's text (a cell, an argument) quoted for a message, cut to `width` characters."""
    t = str(s)
    return repr(t) if len(t) <= width else repr(t[:width]) + f"… ({len(t)} characters)"

