"""A bound on how long Ctrl-C takes: the commands' last resort when Python cannot act on a signal.

Python runs a signal handler (``KeyboardInterrupt`` for SIGINT) in the main thread between two
bytecodes, so a main thread blocked in one long XLA computation (a fit's gradient through a whole UCS
run, a sweep's batch of members: seconds to minutes) does not see Ctrl-C until it returns; users
measured 150 s.  The watchdog is a thread that the signal wakes at once (``signal.set_wakeup_fd``
writes the signal number to a socket it reads); if the process has not ended ``grace`` seconds after
the signal (``GRACEFUL_SECONDS`` while a graceful handler such as the runner's ``StopRequest`` is
installed: it stops at the next call and writes a checkpoint), it prints what is kept (the
command's records are written as they finish, atomically, so they are sound at any instant) and ends
the process with exit code 130.

The command installs it (``with Watchdog("bpmjax-calibrate", kept="...")``); SIGTERM is turned into
``KeyboardInterrupt`` while it is installed, so ``kill`` and Ctrl-C end a command the same way.  The
library never installs it.
"""
from __future__ import annotations

import os
import signal
import socket
import sys
import threading

from bpmjax.core.errors import EXIT_INTERRUPTED

GRACE_SECONDS = 3.0
# while a graceful SIGINT handler of its own is installed (``bpmjax.host.runner.StopRequest``: the run stops
# after the jitted call in progress, about a second, and writes its checkpoint), the process gets this long
GRACEFUL_SECONDS = 60.0


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


class Watchdog:
    """Context manager: SIGINT / SIGTERM end the process within ``grace`` seconds, exit code 130.

    ``kept``: a sentence (or a function returning one) saying what is on disk and how to continue,
    printed when the watchdog has to end the process itself.  Outside the main thread it does nothing."""

    def __init__(self, prog: str, kept="", grace: float = GRACE_SECONDS):
        self.prog, self.kept, self.grace = prog, kept, float(grace)
        self._active = False

    def __enter__(self):
        if threading.current_thread() is not threading.main_thread():
            return self
        self._read, self._write = socket.socketpair()
        self._write.setblocking(False)
        self._previous_fd = signal.set_wakeup_fd(self._write.fileno(), warn_on_full_buffer=False)
        self._previous_term = signal.signal(signal.SIGTERM, _raise_interrupt)
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="bpmjax-watchdog", daemon=True)
        self._thread.start()
        self._active = True
        return self

    def _watch(self):
        try:
            data = self._read.recv(1)
        except OSError:
            return
        if not data or self._done.is_set():
            return
        if data[0] not in (signal.SIGINT, signal.SIGTERM):
            return self._watch()  # another signal (a child's SIGCHLD, say): keep watching
        handler = signal.getsignal(signal.SIGINT)
        # a graceful handler is a Python function of the command's own; SIGINT ignored (SIG_IGN: a command started in
        # the background by a non-interactive shell, or under nohup) is not one: there SIGTERM used to wait the graceful
        # minute while the main thread sat in XLA (found by the watchdog tests run from a backgrounded CI script)
        graceful = callable(handler) and handler not in (signal.default_int_handler, _raise_interrupt)
        if self._done.wait(GRACEFUL_SECONDS if graceful else self.grace):
            return
        kept = self.kept() if callable(self.kept) else self.kept
        print(f"\n{self.prog}: interrupted inside a long computation; ended after {self.grace:g} s"
              + (f"; {kept}" if kept else ""), file=sys.stderr, flush=True)
        os._exit(EXIT_INTERRUPTED)

    def __exit__(self, *exc):
        if not self._active:
            return False
        self._done.set()
        signal.set_wakeup_fd(self._previous_fd)
        signal.signal(signal.SIGTERM, self._previous_term)
        self._write.close()  # wakes the thread (recv returns b"" or fails): it ends
        self._read.close()
        self._active = False
        return False
