"""JAX's persistent compilation cache, for jaxcast programs and the caller's own.

Every query compiles once per accelerator layout and batch size, on its first call (2
to 8 s on a 2-core CPU; see the documentation's Compilation page for what is shared).
The persistent cache keeps the compiled programs on disk, so a later process reuses
them instead of compiling again::

    import jaxcast as jc
    jc.enable_compilation_cache()          # ~/.cache/jaxcast/jax, or $JAXCAST_CACHE_DIR

The ``jaxcast`` command calls it at start-up. The setting is JAX's, process-wide: it
caches every program the process compiles above ``min_compile_time_s``, jaxcast's or not.
"""

from __future__ import annotations

import os

__all__ = ["enable_compilation_cache", "default_cache_dir"]


def default_cache_dir() -> str | None:
    """The folder :func:`enable_compilation_cache` uses when given none:
    ``$JAXCAST_CACHE_DIR`` if set, else ``~/.cache/jaxcast/jax``; ``None`` when
    ``JAXCAST_CACHE_DIR=off``."""
    cache = os.environ.get("JAXCAST_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "jaxcast", "jax")
    return None if cache == "off" else cache


def enable_compilation_cache(path: str | os.PathLike | None = None,
                             min_compile_time_s: float = 0.5) -> str | None:
    """Turn on JAX's persistent compilation cache in ``path``.

    Arguments:
      path: the cache folder (created if missing). ``None``: :func:`default_cache_dir`
        (``$JAXCAST_CACHE_DIR``, else ``~/.cache/jaxcast/jax``).
      min_compile_time_s: programs that compile faster than this are not stored
        (JAX's ``jax_persistent_cache_min_compile_time_secs``).

    Returns:
      The folder in use, or ``None`` where the cache stays off: ``JAXCAST_CACHE_DIR=off``
      with ``path=None``, or a folder that cannot be created (a read-only home: the
      process then runs uncached rather than failing).

    Same as ``jax.config.update("jax_compilation_cache_dir", path)`` plus the minimum
    compile time. Call it before the first query; programs compiled earlier in the
    process are not written back.
    """
    import jax

    cache = default_cache_dir() if path is None else os.fspath(path)
    if cache is None:
        return None
    try:
        os.makedirs(cache, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    except (OSError, AttributeError):  # read-only home or an older JAX: run uncached
        return None
    return cache
