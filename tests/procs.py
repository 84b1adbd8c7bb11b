"""Child processes for the end-to-end tests: output in files, every stop bounded, nothing left behind.

Not a test module (no ``test_`` prefix): the test files ``from procs import ...`` -- with no
tests/__init__.py, pytest's default ("prepend") import mode puts tests/ on ``sys.path``.

* :class:`Proc` -- one subprocess, stdout and stderr each to a file in the test's tmp_path (a full pipe
  must never block it), or both to one ``NAME.log`` (``merged=True``);
* :class:`ProcGroup` -- start many, stop all in reverse order when the ``with`` block (or the fixture
  holding it) ends, pass or fail;
* :func:`free_udp_port` -- a port on 127.0.0.1 nobody is bound to right now.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

from companion.tools.demo import free_port as free_udp_port

__all__ = ["REPO", "Proc", "ProcGroup", "free_udp_port"]

REPO = Path(__file__).resolve().parents[1]
PLANT_LINK = r"quad-plant: link {kind}\S* local [\d.]+:(\d+)"   # plant/cli.py: 'link CONN local HOST:PORT'


class Proc:
    """A subprocess with its output in files: ``NAME.out`` / ``NAME.err``, or one ``NAME.log`` when
    ``merged`` (then :meth:`stdout` and :meth:`stderr` both read it).  ``unbuffered`` sets
    PYTHONUNBUFFERED for a Python child whose output is read while it runs.  Other keywords go to
    :class:`subprocess.Popen` (``cwd`` defaults to the repository)."""

    def __init__(self, tmp_path: Path, name: str, argv: list[str], *, merged: bool = False,
                 unbuffered: bool = False, **popen_kw):
        self.name = name
        if merged:
            self.out = self.err = tmp_path / f"{name}.log"
        else:
            self.out, self.err = tmp_path / f"{name}.out", tmp_path / f"{name}.err"
        popen_kw.setdefault("cwd", REPO)
        if unbuffered:
            popen_kw["env"] = dict(popen_kw.get("env") or os.environ, PYTHONUNBUFFERED="1")
        with open(self.out, "w") as o:
            if merged:
                self.proc = subprocess.Popen(argv, stdout=o, stderr=subprocess.STDOUT, **popen_kw)
            else:
                with open(self.err, "w") as e:
                    self.proc = subprocess.Popen(argv, stdout=o, stderr=e, **popen_kw)

    def stdout(self) -> str:
        return self.out.read_text(errors="replace")

    def stderr(self) -> str:
        return self.err.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def send_signal(self, sig) -> None:
        if self.alive():
            self.proc.send_signal(sig)

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout=timeout)

    def stop(self, sig=signal.SIGTERM, timeout: float = 10.0, check: bool = False) -> int:
        """Send ``sig`` (SIGTERM: the plant writes its exit line and closes its truth log) and wait;
        kill it if it has not exited within ``timeout`` -- and then fail the test if ``check``."""
        self.send_signal(sig)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            if check:
                raise AssertionError(f"{self.name} did not stop on {sig!r}") from None
            return self.proc.returncode

    def kill(self) -> None:
        if self.alive():
            self.proc.send_signal(signal.SIGCONT)    # a stopped process must not outlive us
            self.proc.kill()
        self.proc.wait(timeout=10)

    def wait_for(self, pattern: str, timeout: float) -> re.Match:
        """The first match of ``pattern`` in its stdout, polled; fails if it exits or time runs out first."""
        end = time.monotonic() + timeout
        while True:
            m = re.search(pattern, self.stdout())
            if m:
                return m
            if self.proc.poll() is not None or time.monotonic() > end:
                why = f"exited {self.proc.returncode}" if self.proc.poll() is not None else f"not within {timeout:g} s"
                err = "" if self.err == self.out else f"\nits stderr:\n{self.stderr()[-3000:]}"
                raise AssertionError(f"{self.name}: no {pattern!r} ({why}); its output:\n{self.stdout()[-3000:]}{err}")
            time.sleep(0.05)

    def local_port(self, kind: str = r"\S+", timeout: float = 10.0) -> int:
        """The port the plant's ``--connect`` link of ``kind`` (e.g. "udpin") bound, from its link line."""
        return int(self.wait_for(PLANT_LINK.format(kind=kind), timeout).group(1))


class ProcGroup:
    """Processes started together and stopped together: in reverse order of starting, each with
    :meth:`Proc.stop` (SIGTERM, killed after 10 s) or, with ``kill=True``, killed outright.  Keywords
    given here are defaults for every :meth:`start`."""

    def __init__(self, tmp_path: Path, *, kill: bool = False, **defaults):
        self.tmp, self.kill_on_exit, self.defaults = tmp_path, kill, defaults
        self.started: list[Proc] = []

    def start(self, name: str, argv: list[str], **kw) -> Proc:
        p = Proc(self.tmp, name, argv, **{**self.defaults, **kw})
        self.started.append(p)
        return p

    def __getitem__(self, name: str) -> Proc:
        """The newest process started as ``name``."""
        return next(p for p in reversed(self.started) if p.name == name)

    def stop_all(self) -> None:
        for p in reversed(self.started):
            if self.kill_on_exit:
                p.kill()
            else:
                p.stop()

    def __enter__(self) -> ProcGroup:
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()
