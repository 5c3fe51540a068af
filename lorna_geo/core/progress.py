"""Progress reporting from library code without printing: long functions take an optional
``progress(done, total, message)`` callback; the CLI supplies one that draws a bar."""

from __future__ import annotations

from collections.abc import Callable

ProgressFn = Callable[[int, int, str], None]


def null_progress(done: int, total: int, message: str = "") -> None:
    """The default callback: does nothing."""
