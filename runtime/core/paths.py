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


def unwritable_folder(folder: Path) -> str | None:
    """Why nothing can be written into `folder` (None: something can): a file made and removed
    there, which is the only test that holds for root, read-only mounts and /sys alike."""
    import tempfile

    if not is_folder(folder):
        return "is not a folder"
    try:
        with tempfile.TemporaryFile(dir=folder):
            return None
    except (OSError, ValueError) as exc:
        return f"cannot write into it: {_reason(exc)}"


def unwritable_file(path: Path) -> str | None:
    """Why `path` cannot be written as an output file (None: it can), found before the work that
    fills it, by opening that very name: its folder must exist and take it (a dangling link, a
    loop of links, a name the file system refuses all fail here), or the file exist writable."""
    if is_folder(path):
        return "is a folder, expected a file to write"
    if not is_folder(path.parent):
        return f"its folder {path.parent} does not exist"
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, PRIVATE_FILE)
    except FileExistsError:  # there already (or a dangling link): writable as it is?
        return _unappendable(path)
    except (OSError, ValueError) as exc:
        return f"cannot write: {_reason(exc)}"
    os.close(fd)
    os.unlink(path)
    return None


def _unappendable(path: Path) -> str | None:
    try:
        with path.open("a"):
            return None
    except OSError as exc:
        return f"cannot write: {_reason(exc)}"


def unreadable_file(path: Path) -> str | None:
    """Why `path` cannot be read as an input file (None: it can)."""
    if not is_file(path):
        return "is not a file"
    try:
        with path.open("rb") as handle:
            handle.read(1)
    except (OSError, ValueError) as exc:
        return f"cannot read: {_reason(exc)}"
    return None


def _reason(exc: Exception) -> str:
    """An OSError's own words ("Permission denied"), else the exception (a NUL byte's ValueError)."""
    return (exc.strerror if isinstance(exc, OSError) else None) or str(exc)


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
