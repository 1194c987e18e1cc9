"""The servo stop after a run ended early (``hsa sweep``, ``hsa play``), and what to say when
it failed: one wording for every run that stops the servos on its way out.

Pure apart from the one ``servos.stop(mode)`` call; imports nothing of the project, so the
run cores (hsa_cli.sweep, hsa_cli.play) use it without any other layer.
"""

from __future__ import annotations

from typing import Any

MAX_FAILURE_CHARS = 100  # the reason is one clause of a one-line message


def stop_failure_text(stop_exc: BaseException, cause: BaseException | None) -> str:
    """Why the servo stop after an early end failed, short: "the same fault" when it is
    the error that ended the run again (``cause``: a link that no longer answers fails the
    stop the same way; a Ctrl-C is never that cause), else the first clause of its message
    (or its type's name), cut to MAX_FAILURE_CHARS."""
    if (
        cause is not None
        and type(stop_exc) is type(cause)
        and not isinstance(cause, KeyboardInterrupt)
    ):
        return "the same fault"
    text = str(stop_exc).split(";")[0].strip() or type(stop_exc).__name__
    return text if len(text) <= MAX_FAILURE_CHARS else text[: MAX_FAILURE_CHARS - 3] + "..."


def stop_servos(servos: Any, mode: str, cause: BaseException | None = None) -> str | None:
    """``servos.stop(mode)`` (``servos``: a ServoPort; ``mode`` the rig's on_interrupt,
    "hold" or "home") after a run ended early because of ``cause`` (None: a clean stop
    request). Never raises (the link may be gone, a second Ctrl-C may land): None when the
    stop went out, else :func:`stop_failure_text`."""
    try:
        servos.stop(mode)
    except (Exception, KeyboardInterrupt) as exc:
        return stop_failure_text(exc, cause)
    return None
