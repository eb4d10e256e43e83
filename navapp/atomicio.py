"""Writing whole files crash-safely: the one way navapp replaces a file.

A file is written to a temporary name in its own folder, flushed and fsync'd, renamed over
the final name (``os.replace``, atomic on POSIX and Windows) and the folder is fsync'd, so
a crash or a full disk leaves either the old file or the new one, never a half. Writing a
file over its own input (``calibrate coil-centre --rig rig.json --out rig.json``) is safe:
the input is untouched until the new content is complete.

Errors are ``WriteError``, an ``OSError`` and a ``UserError`` whose message names the file:
``rig.json: cannot write (No such file or directory)``.
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from navapp.errors import UserError


class WriteError(OSError, UserError):
    """A file that could not be written; ``str`` is ``<file>: cannot write (<reason>)``."""

    def __str__(self) -> str:
        return f"{self.filename}: cannot write ({self.strerror})"


def _error(path: Path, e: OSError) -> WriteError:
    return WriteError(e.errno, e.strerror or str(e), str(path))


def _temp_name(path: Path) -> Path:
    """A name beside ``path`` no other writer uses (hidden, ends in ``.tmp``)."""
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")


def check_writable(path: str | Path) -> Path:
    """Refuse, before any work is done, an output whose folder is missing or read-only,
    or that names a folder."""
    path = Path(path)
    folder = path.parent
    if not folder.is_dir():
        raise WriteError(errno.ENOENT, f"folder {folder} does not exist", str(path))
    if path.is_dir():
        raise WriteError(errno.EISDIR, "is a folder", str(path))
    if not os.access(folder, os.W_OK | os.X_OK):
        raise WriteError(errno.EACCES, f"folder {folder} is not writable", str(path))
    return path


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", **kw: Any) -> Iterator[IO[Any]]:
    """A file to write (``"w"`` text, ``"wb"`` bytes) that appears under ``path`` only when
    the block ends without an error; on an error the temporary file is removed."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode {mode!r} (expected 'w' or 'wb')")
    path = Path(path)
    tmp = _temp_name(path)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as e:
        raise _error(path, e) from None
    try:
        with os.fdopen(fd, mode, **kw) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(e, OSError) and not isinstance(e, WriteError):
            raise _error(path, e) from None
        raise
    fsync_dir(path.parent)


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Replace ``path`` by ``data`` atomically; returns the path."""
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def write_text(path: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """Replace ``path`` by ``text`` atomically (``\\n`` line ends kept); returns the path."""
    return write_bytes(path, text.encode(encoding))


def fsync_dir(folder: str | Path) -> None:
    """Make a new or renamed file's directory entry durable too (POSIX; a no-op elsewhere)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
