"""Tests choose JAX's global settings (the library never does): 64-bit on.

float32 cases still run in float32: their models are built with precision "float32".
"""
import jax

jax.config.update("jax_enable_x64", True)

# One persistent compilation cache per test session (a fresh temporary folder, so nothing carries
# over between runs): a program built twice in a session (the same set-up rebuilt, e.g. a sweep
# stopped and resumed) is compiled once.
import tempfile  # noqa: E402

jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="bpmjax-test-jit-"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
