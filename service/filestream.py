"""A file sent from a descriptor already open (service.media.open_media), never reopened by
name: what was checked is what is sent (issue 35). One byte range (``Range: bytes=a-b``, as a
<video> asks) is a 206; several ranges, or another unit, get the whole file (RFC 9110 lets a
server ignore Range); a range past the end is a 416. Read in 64 KiB blocks in a thread, so a
large file streams in bounded memory; the descriptor is closed when the answer ends, is cut
off, or is dropped unsent."""

from __future__ import annotations

import os
import re
from collections.abc import AsyncIterator, Mapping
from email.utils import formatdate

import anyio.to_thread
from starlette.responses import Response, StreamingResponse

CHUNK = 64 * 1024
_RANGE = re.compile(r"bytes=(\d*)-(\d*)")


def _one_range(header: str | None, size: int) -> tuple[int, int] | None | str:
    """(start, end exclusive) of a single satisfiable byte range; None to send the whole file;
    "unsatisfiable" for one that starts past the end."""
    if header is None:
        return None
    m = _RANGE.fullmatch(header.strip())
    if m is None or (not m[1] and not m[2]):
        return None
    if not m[1]:  # the last n bytes
        n = int(m[2])
        return (max(0, size - n), size) if n > 0 else "unsatisfiable"
    start = int(m[1])
    end = min(size, int(m[2]) + 1) if m[2] else size
    if start >= size:
        return "unsatisfiable"
    if end <= start:
        return None
    return start, end


class _Descriptor:
    """Owns the open descriptor: closed once, by the stream or, if never streamed, when collected."""

    def __init__(self, fd: int) -> None:
        self.fd: int | None = fd

    def close(self) -> None:
        fd, self.fd = self.fd, None
        if fd is not None:
            os.close(fd)

    def __del__(self) -> None:
        self.close()

    async def blocks(self, start: int, end: int) -> AsyncIterator[bytes]:
        try:
            offset = start
            while offset < end and self.fd is not None:
                chunk = await anyio.to_thread.run_sync(os.pread, self.fd, min(CHUNK, end - offset), offset)
                if not chunk:
                    break  # the file shrank since it was opened: the client sees a short body
                offset += len(chunk)
                yield chunk
        finally:
            self.close()


def descriptor_response(
    fd: int,
    size: int,
    mtime: float,
    media_type: str,
    request_headers: Mapping[str, str],
    headers: Mapping[str, str],
) -> Response:
    """The answer sending ``fd`` (``size`` bytes when opened): 200, or 206 for one byte range
    (unless an If-Range names another version), or 416. It takes ownership of ``fd``."""
    owner = _Descriptor(fd)
    modified = formatdate(mtime, usegmt=True)
    common = {**headers, "Accept-Ranges": "bytes", "Last-Modified": modified}
    if_range = request_headers.get("if-range")
    span = _one_range(request_headers.get("range"), size) if if_range in (None, modified) else None
    if span == "unsatisfiable":
        owner.close()
        return Response(status_code=416, headers={**common, "Content-Range": f"bytes */{size}"})
    start, end = span if isinstance(span, tuple) else (0, size)
    status = 206 if isinstance(span, tuple) else 200
    out = {**common, "Content-Length": str(end - start)}
    if isinstance(span, tuple):
        out["Content-Range"] = f"bytes {start}-{end - 1}/{size}"
    return StreamingResponse(owner.blocks(start, end), status_code=status, headers=out, media_type=media_type)
