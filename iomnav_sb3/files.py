"""Files that a crash must not leave half written, and names that must stay inside their folder."""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary file beside ``path`` to write; when the block ends without error it is flushed to
    disk and renamed onto ``path``, otherwise removed. A reader, or a process killed meanwhile, sees
    the old file or the new one, never part of one.

    :param path: the file to write; the temporary file keeps its suffix (``model.save`` adds none).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.{secrets.token_hex(4)}.partial{path.suffix}")
    os.close(os.open(partial, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))  # the umask's permissions, as open() gives
    try:
        yield partial
        with partial.open("rb") as written:
            os.fsync(written.fileno())
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through :func:`atomic_path`.

    :param path: the file to write.
    :param text: its new content.
    """
    with atomic_path(path) as partial:
        partial.write_text(text)


def plain_name(name: str, what: str) -> str:
    """``name`` when it is a plain file name (so that a folder joined with it stays that folder's),
    else ``ValueError``.

    :param name: the name to check.
    :param what: what the name is, for the message (e.g. ``--name``).
    """
    if not isinstance(name, str) or name in ("", ".", "..") or any(c in name for c in "/\\\0"):
        raise ValueError(f"{what} must be a plain name (no '/', not '.' or '..'), got {name!r}.")
    return name
