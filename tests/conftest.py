"""Tests choose JAX's global settings (the library never does): 64-bit on.

float32 cases still run in float32: their models are built with precision "float32".
"""
import jax

jax.config.update("jax_enable_x64", True)

# One persistent compilation cache per test session (a fresh temporary folder, so nothing carries
# over between runs): a program built twice in a session (the same set-up rebuilt, e.g. a sweep
# stopped and resumed) is compiled once.
import tempfile  # noqa: E402

import os  # noqa: E402

_CACHE = tempfile.mkdtemp(prefix="bpmjax-test-jit-")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
# the commands a test starts as subprocesses (the sharded sweep, benchmark smoke runs) read the same
# cache: they run while this process waits, so no two writers share it (each pytest-xdist worker has its own)
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1.0"

# Opt-in budget report: BPMJAX_TEST_COMPILE_LOG=path.jsonl appends one line per test with the seconds
# XLA spent compiling during it (setup, call and teardown together), to see where the suite's time goes.
import json  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402

_COMPILE_LOG = os.environ.get("BPMJAX_TEST_COMPILE_LOG")
_compile_seconds = [0.0]
if _COMPILE_LOG:
    def _on_duration(event, seconds, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            _compile_seconds[0] += seconds

    jax.monitoring.register_event_duration_secs_listener(_on_duration)

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        _compile_seconds[0] = 0.0
        t0 = time.perf_counter()
        yield
        with open(_COMPILE_LOG, "a") as fh:
            fh.write(json.dumps({"test": item.nodeid, "seconds": time.perf_counter() - t0,
                                 "compile_seconds": _compile_seconds[0]}) + "\n")
