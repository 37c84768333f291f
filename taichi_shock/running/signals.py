"""Stop signals for long runs: a run that ends cleanly when asked to, and dies with its sweep.

* :class:`StopRequests`: while the runner's loop runs, SIGTERM (what a batch system sends
  before its wall-time kill), SIGINT (Ctrl-C) and SIGHUP only set a flag; the runner then
  checkpoints the step under way and stops (``taichi_shock.running.runner.RunInterrupted``).
* :func:`exit_on_stop_signals`: the ``taichi-shock`` command outside that loop (building a
  scene, an analysis, a sweep, and after a run's stop) turns SIGTERM and SIGHUP into
  ``SystemExit(128 + signal)``, so its open files close and its exit status is the same
  whenever the signal comes.
* :func:`die_with_parent`: a run started by a sweep's worker asks the kernel for SIGTERM when
  that worker dies, so it stops the same way instead of running on as an orphan.
"""

from __future__ import annotations

import contextlib
import os
import sys
from typing import Any

STOP_SIGNALS = ("SIGTERM", "SIGINT", "SIGHUP")
"""What a batch system (SLURM's SIGTERM before the wall-time kill), Ctrl-C or a closed
terminal sends: each ends a run at the next step boundary with a checkpoint."""


class StopRequests:
    """While entered (in the main thread only: Python delivers signals there), a stop signal
    sets ``signum`` instead of acting. A second SIGINT acts as it would have (Ctrl-C twice
    interrupts at once); a repeated SIGTERM or SIGHUP changes nothing (a batch system, or a
    sweep's worker dying, may send several while the run is already stopping)."""

    def __init__(self):
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> StopRequests:
        self._old = _install(STOP_SIGNALS, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        import signal

        if self.signum is None:
            self.signum = signum
            again = " (Ctrl-C again stops at once)" if signum == signal.SIGINT else ""
            print(f"taichi-shock run: {signal_name(signum)} received: stopping at the end of "
                  f"this step, with a checkpoint{again}", file=sys.stderr, flush=True)
            return
        if signum != signal.SIGINT:
            return
        self._restore()
        signal.raise_signal(signum)

    def _restore(self) -> None:
        import signal

        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()

    def __exit__(self, *exc) -> None:
        self._restore()


@contextlib.contextmanager
def exit_on_stop_signals(then_ignore: bool = False):
    """While entered (main thread only), SIGTERM and SIGHUP raise ``SystemExit(128 + signal)``
    instead of killing the process: ``finally`` blocks run, open files close, and the exit
    status is what a shell reports for a process killed by that signal. The runner's loop
    overrides this with :class:`StopRequests` and restores it after; a SIGTERM repeated just
    after a stop then ends the process with the same status. On leaving, the old handlers
    come back, or with ``then_ignore`` (a command whose status is decided, before the
    interpreter's teardown) the signals are ignored."""
    import signal

    def _exit(signum, frame):
        raise SystemExit(128 + signum)

    old = _install(("SIGTERM", "SIGHUP"), _exit)
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, signal.SIG_IGN if then_ignore else handler)


def _install(names, handler) -> dict[int, Any]:
    """``handler`` for the named signals this platform has, in the main thread only (Python
    delivers signals there; elsewhere nothing changes); returns the handlers it replaced."""
    import signal
    import threading

    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for name in names:
            sig = getattr(signal, name, None)
            if sig is not None:
                old[sig] = signal.signal(sig, handler)
    return old


PARENT_ENV = "TAICHI_SHOCK_PARENT_PID"
"""Set by a sweep's worker to its pid: ``taichi-shock run`` then ends with it
(:func:`die_with_parent`)."""


def die_with_parent(parent_pid: int | None = None) -> None:
    """Linux: have the kernel send this process SIGTERM when the thread that started it
    ends (``PR_SET_PDEATHSIG``), so a run whose sweep worker died checkpoints its step and
    exits instead of running on as an orphan that holds the run file; if ``parent_pid`` is
    already gone, SIGTERM now. Set by the process itself at start (a ``preexec_fn`` is not
    safe in a threaded worker)."""
    if sys.platform != "linux":
        return
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if parent_pid is not None and os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGTERM)


def signal_name(signum: int) -> str:
    import signal

    return signal.Signals(signum).name
