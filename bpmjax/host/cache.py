"""The commands' persistent compilation cache: a program compiled once is read back by later commands.

XLA compilation is most of a short command's time (a UCS set-up compiles its initialisation and its
critical-step solver, a run its chunk program, a fit its gradient program: seconds to minutes), and a
resumed fit or a rerun compiles the same programs again.  JAX keeps compiled programs on disk when
``jax_compilation_cache_dir`` is set; the command lines (never the library: it does not change JAX's
global settings) set it with :func:`enable`.

Where: a cache JAX already has (set by the caller or by ``JAX_COMPILATION_CACHE_DIR``: kept with its
own settings), else ``BPMJAX_CACHE_DIR`` (``off`` disables it), else ``$XDG_CACHE_HOME/bpmjax/xla`` (``~/.cache/bpmjax/xla``).  Its size is capped at
``CACHE_MAX_BYTES`` (least recently used programs are dropped), which makes JAX lock the folder with
``filelock`` while it reads or writes: two commands can share it.
"""
from __future__ import annotations

import os

import jax

CACHE_MAX_BYTES = 2 * 1024**3  # 2 GiB; a UCS run's programs take a few MB
MIN_COMPILE_SECONDS = 1.0  # programs that compile faster are not worth a file


def default_dir() -> str | None:
    """The cache folder the commands use (None: switched off by ``BPMJAX_CACHE_DIR=off``)."""
    chosen = os.environ.get("BPMJAX_CACHE_DIR")
    if chosen is not None:
        return None if chosen.strip().lower() in ("", "off", "none", "0") else chosen
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "bpmjax", "xla")


def enable(path: str | None = None) -> str | None:
    """Point JAX's persistent compilation cache at ``path`` (default :func:`default_dir`); returns it.

    A folder that cannot be made (read-only home, say) leaves the cache off: a cache is never a reason
    for a command to fail."""
    configured = jax.config.jax_compilation_cache_dir
    if path is None and configured:
        return configured  # chosen already (by the caller, a test session or JAX_COMPILATION_CACHE_DIR): kept as it is
    path = default_dir() if path is None else path
    if path is None:
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    return path
