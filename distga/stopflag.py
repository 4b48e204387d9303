"""The stop request of a run: SIGTERM, SIGUSR1 or SIGINT ask the run to stop after the
generation in flight (checkpointed, exit 75); a second signal ends the process at once.

A light module (the standard library only), so that ``distga.entry`` can install the
handlers before the heavy imports: a signal that comes while the program is still
starting up is kept, and the run stops after its first generation.
"""

from __future__ import annotations

import os
import signal
import sys
import time


def launcher_rank() -> int:
    """This process's rank as the MPI launcher set it (0 when not launched by one)."""
    for var in ("PMI_RANK", "OMPI_COMM_WORLD_RANK", "PMIX_RANK"):
        if var in os.environ:
            return int(os.environ[var])
    return 0


class StopFlag:
    """Set by SIGTERM, SIGUSR1 or SIGINT; a second signal ends the process at once."""

    #: a repeat within this many seconds is the same request (a scheduler and an
    #: MPI launcher often both deliver the time-limit signal)
    DEBOUNCE_SECONDS = 1.0

    def __init__(self) -> None:
        self.count = 0
        self.first = 0.0
        self.hooks: list = []  # called once, in the handler, at the first signal

    def on_stop(self, hook) -> None:
        """Call ``hook()`` at the first signal (now, if it came already); it must be safe
        in a signal handler and must not raise."""
        self.hooks.append(hook)
        if self.count:
            hook()

    def __call__(self) -> bool:
        return self.count > 0

    def handler(self, signum, frame) -> None:
        now = time.monotonic()
        if self.count and now - self.first < self.DEBOUNCE_SECONDS:
            return
        self.count += 1
        if self.count > 1:
            os._exit(128 + signum)
        self.first = now
        for hook in self.hooks:
            hook()
        if launcher_rank() == 0:  # under mpiexec every rank gets it; rank 0 says so
            print(
                f"distga: signal {signal.Signals(signum).name}: stopping; the log keeps what "
                "is committed (resume it)",
                file=sys.stderr,
                flush=True,
            )

    SIGNALS = (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT)

    def install(self) -> dict:
        """Install the handlers; returns the previous ones (for ``restore``)."""
        return {s: signal.signal(s, self.handler) for s in self.SIGNALS}

    def ignore(self) -> None:
        """Ignore the signals from now on: the run has ended and its exit code is set.
        (Python puts back the default action, which kills, before MPI finalises, so a
        repeat of the request during the shutdown would end the process with it.)"""
        for s in self.SIGNALS:
            signal.signal(s, signal.SIG_IGN)

    @staticmethod
    def restore(previous: dict) -> None:
        for s, h in previous.items():
            signal.signal(s, h)
