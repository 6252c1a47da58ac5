"""Path checks that answer instead of raising for names no file system accepts (too long, a NUL
byte): a user's path is checked, and a bad one named, before anything is opened."""

from __future__ import annotations

from pathlib import Path


def is_folder(path: Path) -> bool:
    """`path.is_dir()`, False for names no file system accepts (too long, a NUL byte) instead of raising."""
    try:
        return path.is_dir()
    except (OSError, ValueError):
        return False


def is_file(path: Path) -> bool:
    """`path.is_file()`, False for names no file system accepts instead of raising."""
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False
