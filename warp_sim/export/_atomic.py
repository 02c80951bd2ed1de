"""Atomic file output shared by the exporters: write to a temp file beside the target, then
``os.replace`` it, so a reader never sees a half-written file and a failed export leaves the old
file (if any) untouched."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable, Iterator


def check_output_path(path: str | os.PathLike, allowed_suffixes: Iterable[str], what: str) -> str:
    """Return ``path`` as a string after checking its extension and that its folder exists.

    Raises ValueError (unsupported extension) or FileNotFoundError (missing folder), both naming
    the path.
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
def atomic_output(path: str | os.PathLike, allowed_suffixes: Iterable[str], what: str) -> Iterator[str]:
    """Yield a temp path with the same extension in the same folder; on success move it to ``path``.

    The temp path keeps the extension because the writers (USD, ffmpeg, Pillow) pick the format
    from it.
    """
    path = check_output_path(path, allowed_suffixes, what)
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


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
