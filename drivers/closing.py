"""The with-block of everything that owns a thread, a bus or a file: leaving the block calls `close()`."""
from __future__ import annotations

from typing import Self


class Closing:
    """A context manager whose exit is `close()` (whatever it returns is dropped, an exception goes on)."""

    def close(self) -> object:
        """Release what the object holds; the subclass says what."""
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
