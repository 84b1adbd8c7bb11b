"""Stopping a loop process on SIGTERM / SIGINT (the companion, the fault proxy): no imports beyond the
standard library, so a light tool can use it."""
from __future__ import annotations

import signal


def stop_on_signals(loop) -> list[int]:
    """SIGTERM (a supervisor, a test) and SIGINT (Ctrl-C) set ``loop.running = False``; the signals seen
    are appended to the returned list (exit 130 after SIGINT, as a shell expects).  Installed explicitly:
    a process started in the background of a non-interactive shell inherits SIGINT ignored, and Python
    then never raises KeyboardInterrupt."""
    seen: list[int] = []

    def stop(signum, _frame):
        seen.append(signum)
        loop.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    return seen
