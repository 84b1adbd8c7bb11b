"""Progress for long work: a bar with ETA on a terminal, plain lines in a log.

A carriage-return bar written into a file or a CI log is a mess of frames, so off a TTY the
same progress comes as whole lines, at most one per ``every`` fraction or ``period`` seconds.
"""
from __future__ import annotations

import sys
import time


def _eta(seconds: float) -> str:
    if seconds != seconds or seconds == float("inf"):
        return "?"
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """``update(done, note)`` with ``done`` in [0, total]; ``close()`` at the end."""

    def __init__(self, total: float, desc: str, unit: str = "", *, stream=None, every: float = 0.1,
                 period: float = 15.0, tty: bool | None = None):
        self.total, self.desc, self.unit = total, desc, unit
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.every, self.period = every, period
        self.t0 = time.monotonic()
        self._last_frac, self._last_t, self.done = -1.0, -1e9, 0.0
        self._bar = None
        if self.tty:
            import shutil

            from tqdm import tqdm
            # A terminal that reports 0 columns (a bare pty) would get an empty bar: assume 80 there.
            self._bar = tqdm(total=total, desc=desc, unit=unit or "it", file=self.stream, leave=False,
                             ncols=shutil.get_terminal_size((80, 24)).columns or 80)

    def update(self, done: float, note: str = "") -> None:
        done = min(max(done, 0.0), self.total)
        if self._bar is not None:
            self._bar.update(done - self._bar.n)
            if note:
                self._bar.set_postfix_str(note, refresh=False)
            self.done = done
            return
        self.done = done
        frac = done / self.total if self.total else 1.0
        now = time.monotonic()
        if frac - self._last_frac >= self.every or now - self._last_t >= self.period or (frac >= 1 and self._last_frac < 1):
            elapsed = now - self.t0
            eta = elapsed * (1 - frac) / frac if frac > 0 else float("nan")
            print(f"{self.desc}: {done:g}/{self.total:g}{(' ' + self.unit) if self.unit else ''} "
                  f"({frac * 100:.0f} %), {_eta(elapsed)} elapsed, ETA {_eta(eta)}{('; ' + note) if note else ''}",
                  file=self.stream, flush=True)
            self._last_frac, self._last_t = frac, now

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
