"""A failed run's error text: kept plain (no terminal colour codes) and read for its cause.

The dispatcher records each attempt's error as a header ("stage policy KEY failed:") and the
traceback below it; Ray's tracebacks carry ANSI colour codes. The store keeps every attempt's
error (service.queue.error_history), each after an "[attempt N]" marker; the cause shown
first on the pages and in `higoc runs show` is the last attempt's exception line.
"""

from __future__ import annotations

import re

# CSI sequences (colours, cursor moves: ESC [ ... final byte) and the two-byte escapes
_ANSI = re.compile(r"\x1b\[[0-?]*[ -/]*[@-~]|\x1b[@-Z\\-_]")
# the marker service.queue.error_history puts before each later attempt's error
ATTEMPT_MARKER = re.compile(r"\n\n\[attempt \d+\] ")


def strip_ansi(text: str) -> str:
    """``text`` without ANSI escape sequences (Ray colours its tracebacks' headers)."""
    return _ANSI.sub("", text)


def failure_cause(error: str | None) -> str | None:
    """The cause of a run's failure from its stored error: the last attempt's exception line,
    the line that names the exception ("ValueError: cfgs: ..."), not the dispatcher's header
    above the traceback. Where the attempt's error has a traceback, that is the first line at
    the margin after its last frame (the exception's message may run on below it); without
    one (a time bound, a lost worker), its last line. None for no error."""
    if not error:
        return None
    attempt = ATTEMPT_MARKER.split(strip_ansi(error))[-1]
    lines = [line.rstrip() for line in attempt.splitlines()]
    last_frame = max((i for i, line in enumerate(lines) if line.startswith("  File ")), default=None)
    if last_frame is not None:
        for line in lines[last_frame + 1 :]:
            if line.strip() and not line[0].isspace():
                return line
    filled = [line for line in lines if line.strip()]
    return filled[-1].strip() if filled else None
