"""The pictures of a run the dashboard shows: files in <artifact root>/media/<evaluation key>/,
made on request from the CLI (`higoc render RUN`, `higoc plot value-map RUN`, `higoc plot
subgoals RUN`; higoc.viz). The API only lists and sends them: it draws nothing, and loads
neither torch nor a simulator. Files only: no SQL, no HTTP (the run's evaluation key
comes from service.records.run_evaluation_key).

Nothing is read through a link (issue 35): below the artifact root, ``media``, the run's folder
and the file are each opened relative to the descriptor of the one above with ``O_NOFOLLOW``,
so a link anywhere on the way (a linked media folder, a file swapped with a link between a
check and the open) is refused rather than followed, and a picture is sent from the
descriptor opened (`open_media`), never reopened by name. A file that vanishes while the
folder is listed is left out. (The artifact root itself is the operator's setting and may be
a link.)
"""

from __future__ import annotations

import errno
import os
import re
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple, TypedDict

from higoc.config import MEDIA_DIR, MEDIA_NAME_PATTERN
from service.errors import NotFound

_NAME = re.compile(MEDIA_NAME_PATTERN)
# an evaluation key is one path component (32 hex digits as higoc.config.keys writes it)
_KEY = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,127}")
MEDIA_TYPES = {
    ".gif": "image/gif",
    ".mp4": "video/mp4",
    ".png": "image/png",
    ".svg": "image/svg+xml",
    ".pdf": "application/pdf",
}
# a browser opens these as documents when navigated to: they are sent as attachments
DOCUMENT_TYPES = frozenset({"image/svg+xml", "application/pdf"})

_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | _CLOEXEC
# O_NONBLOCK: a FIFO under the name opens at once (and is then refused) instead of waiting for a writer
_FILE_FLAGS = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0) | _CLOEXEC
# an open that met a link (ELOOP; some systems say ENOTDIR or EMLINK), a missing name, a non-folder
_ABSENT = frozenset({errno.ENOENT, errno.ENOTDIR, errno.ELOOP, errno.EMLINK})


class MediaRecord(TypedDict):
    name: str
    media_type: str
    size_bytes: int


class MediaFile(NamedTuple):
    """One picture, open: the caller sends it from ``fd`` and closes it."""

    fd: int
    name: str
    media_type: str
    size_bytes: int
    mtime: float


def media_folder(root: Path, key: str) -> Path:
    return Path(root) / MEDIA_DIR / key


def media_type(name: str) -> str | None:
    """The media type of a picture's name; None for a name the media folder may not hold."""
    if not _NAME.fullmatch(name):
        return None
    return MEDIA_TYPES[os.path.splitext(name)[1]]


@contextmanager
def _open_folder(root: Path, key: str) -> Iterator[int | None]:
    """The descriptor of <root>/media/<key>, ``media`` and ``key`` each opened relative to the
    folder above without following a link; None when either is missing, not a folder or a link."""
    if not _KEY.fullmatch(key):
        yield None
        return
    try:
        root_fd = os.open(root, os.O_RDONLY | os.O_DIRECTORY | _CLOEXEC)
    except OSError as exc:
        if exc.errno in _ABSENT:
            yield None
            return
        raise
    fds = [root_fd]
    try:
        for part in (MEDIA_DIR, key):
            try:
                fds.append(os.open(part, _DIR_FLAGS, dir_fd=fds[-1]))
            except OSError as exc:
                if exc.errno in _ABSENT:
                    yield None
                    return
                raise
        yield fds[-1]
    finally:
        for fd in fds:
            os.close(fd)


def list_media(root: Path, key: str | None) -> list[MediaRecord]:
    """The folder's pictures by name (episode GIFs first, then the figures): regular files
    under a picture's name only; links, folders and files that vanish meanwhile are left out."""
    if key is None:
        return []
    out: list[MediaRecord] = []
    with _open_folder(root, key) as folder:
        if folder is None:
            return []
        with os.scandir(folder) as entries:  # scandir(fd): stat() below is fstatat on this folder
            for entry in entries:
                kind = media_type(entry.name)
                if kind is None:
                    continue
                try:
                    st = entry.stat(follow_symlinks=False)
                except FileNotFoundError:
                    continue  # deleted since the folder was read
                if stat.S_ISREG(st.st_mode):
                    out.append(MediaRecord(name=entry.name, media_type=kind, size_bytes=st.st_size))
    return sorted(out, key=lambda m: (not m["name"].startswith("episode-"), m["name"]))


def open_media(root: Path, key: str | None, name: str) -> MediaFile:
    """One picture, opened (the caller closes ``fd``); NotFound for any name that is not a
    regular file under a picture's name in the run's folder, reached without a link."""
    kind = media_type(name)
    if key is None or kind is None:
        raise NotFound("media file", name)
    with _open_folder(root, key) as folder:
        if folder is None:
            raise NotFound("media file", name)
        try:
            fd = os.open(name, _FILE_FLAGS, dir_fd=folder)
        except OSError as exc:
            if exc.errno in _ABSENT:
                raise NotFound("media file", name) from None
            raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise NotFound("media file", name)
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return MediaFile(fd, name, kind, st.st_size, st.st_mtime)
