"""Ctrl-C and SIGTERM end a command within seconds even inside one long XLA computation (bpmjax.host.watchdog).

Each case is a small Python process (a few seconds: JAX import, one tiny program); they run side by side.
"""
import signal
import subprocess
import sys
import time

import pytest

from bpmjax.core.errors import EXIT_INTERRUPTED

GRACE = 1.0
# blocked in one XLA computation (a loop of ~2e9 multiply-adds: far longer than the test waits),
# or in Python, where KeyboardInterrupt arrives at once and the command ends by itself
SCRIPT = """
import signal, sys, time
import jax, jax.numpy as jnp
from bpmjax.host.watchdog import Watchdog

# SIGINT as a terminal starts a command ("default"), or ignored as a backgrounded non-interactive shell or nohup
# starts it ("ignored"): a child inherits the disposition, so the test sets it rather than take the runner's
signal.signal(signal.SIGINT, signal.default_int_handler if sys.argv[2] == "default" else signal.SIG_IGN)

x = jnp.ones(4)
# compiled before "start": the signal must find the process inside the computation, not in XLA's compiler
# (which takes many seconds on a loaded machine and made this test flaky there)
long = jax.jit(lambda x: jax.lax.fori_loop(0, 2_000_000_000, lambda i, a: a * 1.0000001 + 1e-9, x)).lower(x).compile()
with Watchdog("prog", kept="the records are kept in DIR", grace={grace}):
    try:
        print("start", flush=True)
        if sys.argv[1] == "xla":
            long(x).block_until_ready()
        else:
            time.sleep(60)
    except KeyboardInterrupt:
        print("main thread: KeyboardInterrupt", flush=True)
        sys.exit(0)
print("finished", flush=True)
"""


def _start(where, sigint="default"):
    p = subprocess.Popen([sys.executable, "-c", SCRIPT.format(grace=GRACE), where, sigint], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "start"
    time.sleep(0.5)  # inside the computation
    return p


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_ends_a_long_computation_within_the_grace(sig):
    p = _start("xla")
    t0 = time.perf_counter()
    p.send_signal(sig)
    out, err = p.communicate(timeout=GRACE + 30)
    latency = time.perf_counter() - t0
    # either the main thread saw it (jaxlib may return to Python) or the watchdog ended the process
    if p.returncode == EXIT_INTERRUPTED:
        assert "interrupted inside a long computation" in err and "the records are kept in DIR" in err
    else:
        assert p.returncode == 0 and "main thread: KeyboardInterrupt" in out, (p.returncode, out, err)
    assert "finished" not in out
    assert latency < GRACE + 5.0, latency


def test_a_main_thread_that_answers_is_left_alone():
    p = _start("python")
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0 and "main thread: KeyboardInterrupt" in out
    assert "interrupted inside a long computation" not in err


def test_sigterm_ends_a_command_whose_sigint_is_ignored_within_the_grace():
    """``nohup bpmjax-calibrate fit &`` then ``kill``: SIGINT is ignored there (SIG_IGN), which is not a graceful handler
    of the command's own, so the watchdog ends the process after its grace (exit 130), not after the graceful minute
    (before: the main thread saw SIGTERM only when the computation returned, 7.4 s here)."""
    p = _start("xla", sigint="ignored")
    t0 = time.perf_counter()
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=GRACE + 30)
    latency = time.perf_counter() - t0
    assert p.returncode == EXIT_INTERRUPTED and "interrupted inside a long computation" in err, (p.returncode, out, err)
    assert "finished" not in out
    assert latency < GRACE + 5.0, latency
