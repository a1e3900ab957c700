"""The ``dagcraft`` command line."""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    return 0
