"""Path checks that answer instead of raising for names no file system accepts (too long, a NUL
byte): a user's path is checked, and a bad one named, before anything is opened. And the private
files of a session (logs, crash reports): 0600 in folders made 0700."""

from __future__ import annotations

import os
from pathlib import Path
from typing import BinaryIO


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


# --- private files: logs and crash reports are about a child ---------------------------------
PRIVATE_FILE = 0o600
PRIVATE_FOLDER = 0o700


def make_private_folder(folder: Path) -> None:
    """Create `folder` and its missing parents 0700. A folder that already exists keeps its mode:
    it is the user's (their `logs/` may be shared on purpose), and the files in it are 0600 anyway."""
    missing = [path for path in (folder, *folder.parents) if not path.exists()]
    for path in reversed(missing):
        try:
            path.mkdir(mode=PRIVATE_FOLDER)
        except FileExistsError:  # made by someone else meanwhile: theirs, left as it is
            continue
        os.chmod(path, PRIVATE_FOLDER)  # ours: mkdir's mode is cut by the umask


def open_private(path: Path) -> BinaryIO:
    """`path` opened for writing as a new or emptied 0600 file, never through a symbolic link."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, PRIVATE_FILE)
    os.fchmod(fd, PRIVATE_FILE)  # an existing file of ours, or the umask, may have left it wider
    return os.fdopen(fd, "wb")
