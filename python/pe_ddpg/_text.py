"""Text from outside (a damaged file, an exception about one) made safe to show on one line of a terminal."""

from __future__ import annotations

__all__ = ["one_line"]

_LIMIT = 500


def one_line(text: object, limit: int = _LIMIT) -> str:
    """``text`` with every character that is not printable (newlines, escape codes) written as its escape sequence,
    and cut to ``limit`` characters: a hostile file cannot colour, move or clear the terminal through a message."""
    shown = "".join(char if char.isprintable() else repr(char)[1:-1] for char in str(text))
    return shown if len(shown) <= limit else shown[:limit - 3] + "..."
