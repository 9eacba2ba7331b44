"""Atomic file output: a file is either the old one or the whole new one, never half.

Every file torchpt writes (images, benchmark tables and plots, reference caches) goes
through :func:`atomic_path`: the writer fills a temporary file in the same folder,
which then replaces the target in one ``os.replace``. An interrupted or failed write
leaves the old file (if any) and no temporary behind.
"""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from torchpt.errors import TorchptError


def final_mode(p: Path) -> int:
    """The mode an ordinary write of ``p`` would leave: an existing file's, else 0666 less the umask."""
    try:
        return p.stat().st_mode & 0o7777
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path`` (same suffix, so format-sniffing writers
    such as OpenImageIO or matplotlib pick the right format); on a clean exit it replaces
    ``path``. On any exception the temporary is removed and ``path`` is untouched.

    Raises:
        TorchptError: naming ``path`` when its folder is missing or not writable, or
            ``path`` is a folder.
    """
    p = Path(path)
    if not p.parent.is_dir():
        raise TorchptError(f"{p}: output folder {p.parent} does not exist")
    if p.is_dir():
        raise TorchptError(f"{p}: is a folder, not a file")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}.", suffix=p.suffix, dir=p.parent)
    except OSError as e:
        raise TorchptError(f"{p}: cannot write to the folder {p.parent}: {e.strerror}") from None
    os.close(fd)
    try:
        yield Path(tmp)
        # mkstemp creates the file owner-only (0600); the finished file gets the mode an
        # ordinary write would give it.
        os.chmod(tmp, final_mode(p))
        os.replace(tmp, p)
    except OSError as e:
        raise TorchptError(f"{p}: cannot write: {e.strerror}") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    p = Path(path)
    with atomic_path(p) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return p
