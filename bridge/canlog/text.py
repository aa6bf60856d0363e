"""What the text readers (candump, asc) share: a bad line as an exception with its reason, and the
file's lines with their numbers."""
from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path


class _Bad(Exception):
    """A line that is not a frame; args[0] is the reason."""



def _text_lines(path: Path) -> Iterator[tuple[int, str, bool]]:
    """(1-based line number, line without its ending, terminated by a newline)."""
    with open(path, encoding="latin-1", newline="\n") as f:
        for lineno, raw in enumerate(f, 1):
            yield lineno, raw.rstrip("\r\n"), raw.endswith("\n")


def _is_text(line: str) -> bool:
    if line.isascii() and line.isprintable():
        return True
    return line.isascii() and line.replace("\t", " ").isprintable()
