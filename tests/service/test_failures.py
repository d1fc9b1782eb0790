"""A failed run's cause from its stored error (service.failures): the last attempt's exception
line whatever the dispatcher, Ray or the queue put around it, and no colour codes."""

from __future__ import annotations

import traceback

from service.failures import failure_cause, strip_ansi
from service.queue import error_history

RAY = (
    "stage policy f1a82e failed:\n"
    "\x1b[36mray::policy-batch:2:f1a82e()\x1b[39m (pid=4242, ip=127.0.0.1)\n"
    '  File "/repo/workers/tasks.py", line 226, in _run_policy_batch\n'
    "    outcomes = pipeline.build_policies(cfgs, out_paths, inputs, sinks)\n"
    "               ^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^^\n"
    '  File "/repo/higoc/pipeline/batched.py", line 88, in build_policies\n'
    '    raise ValueError("cfgs: members of one batch must have distinct seeds")\n'
    "ValueError: cfgs: members of one batch must have distinct seeds"
)


def _raised(exc: BaseException) -> str:
    try:
        raise exc
    except BaseException as e:
        return "".join(traceback.format_exception(e))


def test_the_cause_is_the_exceptions_line_not_the_header() -> None:
    assert failure_cause(RAY) == "ValueError: cfgs: members of one batch must have distinct seeds"
    assert RAY.splitlines()[0] == "stage policy f1a82e failed:"  # what the page showed before


def test_the_last_attempts_cause_whatever_came_before() -> None:
    stored = error_history(None, 1, RAY)
    stored = error_history(stored, 2, "stage policy f1a82e ran past its time bound of 600 s: cancelled")
    assert failure_cause(stored) == "stage policy f1a82e ran past its time bound of 600 s: cancelled"
    stored = error_history(stored, 3, "stage policy k failed:\n" + _raised(KeyError("goal_model")))
    assert failure_cause(stored) == "KeyError: 'goal_model'"


def test_a_message_over_several_lines_gives_its_first() -> None:
    # a chained exception with a message that runs on: the final exception's own first line
    try:
        try:
            raise OSError("disk full")
        except OSError as inner:
            raise RuntimeError("could not write the artifact\nat /var/a.pt") from inner
    except RuntimeError as e:
        text = "".join(traceback.format_exception(e))
    assert failure_cause(text) == "RuntimeError: could not write the artifact"


def test_colour_codes_are_stripped_where_errors_are_kept() -> None:
    stored = error_history(None, 1, RAY)
    assert "\x1b" not in stored and "ray::policy-batch:2:f1a82e() (pid=4242" in stored
    assert "\x1b" not in error_history(stored, 2, "\x1b[31mboom\x1b[0m") and stored in error_history(stored, 2, "x")
    assert strip_ansi("\x1b[1;31mred\x1b[0m \x1b[2Kplain") == "red plain"
    assert failure_cause(None) is None and failure_cause("") is None
