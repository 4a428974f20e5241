"""Files that a crash must not leave half written, folders that one writer at a time may change,
names that must stay inside their folder, and one-line messages for the errors of the file system."""

from __future__ import annotations

import errno
import json
import os
import re
import secrets
import socket
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

MAX_JSON_DEPTH = 64  # deeper than any file this package writes; Python's parser fails far deeper
_JSON_STRINGS = re.compile(rb'"(?:[^"\\]|\\.)*"')

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None
    import msvcrt

LOCK_FILE = ".writer.lock"
NO_SPACE = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)
NOT_ALLOWED = (errno.EACCES, errno.EPERM, errno.EROFS)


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
    except OSError as error:  # a full disk: name the file, not the temporary one or a library's internals
        raise OSError(error.errno, error.strerror or str(error), str(path)) from None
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


class FolderInUseError(ValueError):
    """Another process holds the folder's writer lock."""


@contextmanager
def writer_lock(folder: str | Path, fix: str = "wait for it to end, or choose another --out") -> Iterator[Path]:
    """Hold ``folder``'s writer lock while the block runs, or raise :class:`FolderInUseError` at once
    naming the folder and the process that holds it.

    The lock is the operating system's (``flock``) on ``<folder>/.writer.lock``, so a process that
    dies, however it dies, holds it no longer; the file, which names the holder, is removed when the
    block ends.

    :param folder: the folder (created when missing).
    :param fix: what the refused writer can do, for the message.
    :return: the lock file.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_FILE
    while True:
        descriptor = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        holder = _other_holder(descriptor)
        if holder is not None:
            os.close(descriptor)
            raise FolderInUseError(f"{folder} is being written by another process ({holder}); {fix}.")
        try:
            if os.stat(path).st_ino == os.fstat(descriptor).st_ino:
                break  # not a file that its last holder removed meanwhile
        except FileNotFoundError:
            pass
        os.close(descriptor)
    try:
        os.ftruncate(descriptor, 0)
        holder = f"pid {os.getpid()} on {socket.gethostname()}, since {time.strftime('%Y-%m-%d %H:%M:%S %Z')}"
        os.write(descriptor, holder.encode())
        yield path
    finally:
        path.unlink(missing_ok=True)  # before the lock goes: a waiting writer then sees a removed file
        os.close(descriptor)


def refuse_if_written(folder: str | Path, fix: str = "wait for it to end, or choose another --out") -> None:
    """:class:`FolderInUseError` when another process holds ``folder``'s writer lock, at once and
    creating nothing (a quick look before slower checks; :func:`writer_lock` takes the lock).

    :param folder: the folder.
    :param fix: what the refused writer can do, for the message.
    """
    try:
        descriptor = os.open(Path(folder) / LOCK_FILE, os.O_RDWR)
    except OSError:  # no lock file: nobody holds it (or the folder is no folder: said elsewhere)
        return
    try:
        holder = _other_holder(descriptor)
    finally:
        os.close(descriptor)  # and with it the lock, if it was taken
    if holder is not None:
        raise FolderInUseError(f"{folder} is being written by another process ({holder}); {fix}.")


def _other_holder(descriptor: int) -> str | None:
    """Take the lock of an open lock file: None, or who holds it (what it says) when another does."""
    try:
        if fcntl is not None:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        else:
            msvcrt.locking(descriptor, msvcrt.LK_NBLCK, 1)
    except OSError:
        try:
            return os.pread(descriptor, 200, 0).decode(errors="replace").strip() or "a process starting up"
        except OSError:
            return "a process that did not say which"
    return None


def writable_folder(path: str | Path, what: str) -> Path:
    """``path`` when it is a folder that this process can write in, or one it can create; otherwise
    ``ValueError`` saying why, before anything is done that would fail later.

    :param path: the folder.
    :param what: how the user named it, for the message (e.g. ``--out``).
    """
    path = Path(path)
    existing = path
    while not existing.is_dir():
        if existing.exists() or existing.is_symlink():
            raise ValueError(f"{what} {path}: {existing} is a file, not a folder; choose another {what}.")
        existing = existing.parent
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as error:
        raise ValueError(
            f"{what} {path}: cannot write in {existing} ({error.strerror}); choose another {what} or make it writable."
        ) from None
    return path


def describe_os_error(error: OSError) -> str:
    """A one-line message for a failed file operation: what failed, where, and what to do.

    :param error: the error, with its ``errno`` and ``filename`` where the system gave them.
    """
    where = f" ({error.filename})" if error.filename else ""
    reason = error.strerror or str(error)
    if error.errno in NO_SPACE:
        fix = "free disk space (or raise the file size limit), then run the same command again: a training resumes"
    elif error.errno in NOT_ALLOWED:
        fix = "make the folder writable, or choose another --out"
    elif error.errno in (errno.ENOTDIR, errno.EISDIR, errno.EEXIST):
        fix = "a file stands where a folder is needed, or the other way round: choose another path"
    else:
        fix = "check the path, then run the same command again"
    return f"{reason}{where}; {fix}."


def json_depth(text: str | bytes) -> int:
    """How deeply the arrays and objects of a JSON text nest (0 for a plain value), counted without parsing.

    :param text: the JSON text.
    """
    data = text.encode() if isinstance(text, str) else text
    codes = np.frombuffer(_JSON_STRINGS.sub(b'""', data), dtype=np.uint8)
    steps = np.isin(codes, (ord("["), ord("{"))).astype(np.int64) - np.isin(codes, (ord("]"), ord("}")))
    return int(np.cumsum(steps).max(initial=0))


def parse_json(text: str, what: str) -> Any:
    """``json.loads(text)``, refusing nesting deeper than :data:`MAX_JSON_DEPTH` before it parses;
    ``ValueError`` naming ``what`` for that or for text that is not JSON.

    :param text: the JSON text.
    :param what: what it is, for the message (e.g. a file and line).
    """
    if json_depth(text) > MAX_JSON_DEPTH:
        raise ValueError(f"{what} nests deeper than {MAX_JSON_DEPTH} levels: not a file this package wrote (damaged?)")
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"{what} is not JSON ({error})") from None


def read_json(path: str | Path) -> Any:
    """The JSON value in the file ``path`` (see :func:`parse_json`); ``ValueError`` naming it.

    :param path: the file.
    """
    try:
        return parse_json(Path(path).read_text(), str(path))
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"{path} is not readable ({error})") from None
