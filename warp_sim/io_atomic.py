"""Atomic file writes, the one implementation of the project: write a temp file beside the
target, then ``os.replace`` it, so a reader never sees a half-written file and a failed write
leaves the old file (if any) untouched.

* :func:`atomic_path` yields a temp *path* (same folder, same extension) for writers that open
  the file themselves (USD, ffmpeg, Pillow pick the format from the extension);
* :func:`atomic_open` yields an open file object;
* :func:`atomic_write_text` / :func:`atomic_write_bytes` write a whole string / bytes;
* :func:`check_output_path` checks an output path's extension and folder up front.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable, Iterator


def check_output_path(path: str | os.PathLike, allowed_suffixes: Iterable[str], what: str) -> str:
    """Return ``path`` as a string after checking its extension and that its folder exists.

    Raises ValueError (unsupported extension, or a folder) or FileNotFoundError (missing
    folder), both naming the path.
    """
    path = os.fspath(path)
    allowed = tuple(s.lower() for s in allowed_suffixes)
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in allowed:
        raise ValueError(f"{path}: unsupported extension {suffix or '(none)'!r} for {what}; "
                         f"use one of {', '.join(allowed)}")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"{path}: output folder {folder} does not exist")
    if os.path.isdir(path):
        raise ValueError(f"{path}: is a folder, expected a {what} file path")
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """Yield a temp path with the same extension in the same folder; when the block exits
    without an exception, move it onto ``path``; otherwise remove it and re-raise."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    stem, suffix = os.path.splitext(os.path.basename(path))
    fd, tmp_path = tempfile.mkstemp(prefix=f".{stem}.", suffix=f".tmp{suffix}", dir=folder)
    os.close(fd)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual mode
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp_path)
        raise


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, allowed_suffixes: Iterable[str], what: str) -> Iterator[str]:
    """:func:`check_output_path`, then :func:`atomic_path`."""
    with atomic_path(check_output_path(path, allowed_suffixes, what)) as tmp_path:
        yield tmp_path


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb", encoding: str | None = None):
    """Yield a file object open on a temp file (``mode`` "w" or "wb"); replaces ``path`` on success."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open mode must be 'w' or 'wb', got {mode!r}")
    with atomic_path(path) as tmp_path:
        with open(tmp_path, mode, encoding=encoding if "b" not in mode else None) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())  # on disk before the rename: a crash leaves the old or the new file


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> None:
    with atomic_open(path, "w", encoding=encoding) as fh:
        fh.write(text)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
