"""Size buckets: compiled programs are specialised to array shapes, so batches and
tables are padded up to a few sizes instead of compiling for each."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["SMALLEST_TABLE", "batch_bucket", "chunk_rows", "bucket", "table_bucket", "stack_bucket",
           "pad_rows", "pad_rows_with_last", "row_range",
           "joined_rows"]

#: The fewest rows a traversal view pads a table (triangles, nodes, cells) to, so every
#: small mesh shares one compiled program per query (at most about 0.4 MB of padding).
SMALLEST_TABLE = 8192


def bucket(n: int, smallest: int = 1) -> int:
    """The smallest power of two ``>= max(n, smallest)``."""
    return 1 << (max(int(n), int(smallest), 1) - 1).bit_length()


def _sixteenths(n: int, smallest: int) -> int:
    """``max(n, smallest)`` rounded up to a sixteenth of the next power of two."""
    n = max(int(n), smallest)
    step = max((1 << (n - 1).bit_length()) // 16, 1)
    return -(-n // step) * step


def batch_bucket(n: int) -> int:
    """The batch size a concrete batch of ``n`` rays or points is padded to: 64 for up
    to 64, else ``n`` rounded up to a sixteenth of the next power of two (at most 1/8
    more work), so batches of similar sizes share one compiled program."""
    return _sixteenths(n, 64)


def chunk_rows(n: int, most: int) -> int:
    """Rows per chunk when ``n`` rows are cut into equal chunks of at most ``most`` (a
    power of two) rows: a :func:`batch_bucket` size, the last chunk padded to it, so
    every chunk shares one compiled program."""
    chunks = -(-max(int(n), 1) // most)
    return min(batch_bucket(-(-max(int(n), 1) // chunks)), most)


def table_bucket(n: int) -> int:
    """The rows a traversal view pads a table of ``n`` rows to: at least
    :data:`SMALLEST_TABLE`, else rounded up to a sixteenth of the next power of two (at
    most 1/8 more memory: for tables that can be large, such as a grid's cells)."""
    return _sixteenths(n, SMALLEST_TABLE)


def stack_bucket(n: int) -> int:
    """The stack entries a traversal view gives each lane for trees that need ``n``: a
    power of two, at least 32, so trees of similar depth share one compiled program (the
    stack is updated in place; its size costs memory, not time)."""
    return bucket(n, 32)


def _host_view(x) -> np.ndarray | None:
    """``x``'s values as NumPy where that costs no copy between memories and no wait: a
    NumPy array, or a computed array on one CPU device; else ``None`` (traced, sharded,
    on an accelerator, or still being computed: reading it would block the caller,
    where XLA's operations are queued behind the computation)."""
    if isinstance(x, np.ndarray):
        return x
    if (isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer) and x.is_fully_addressable
            and len(x.devices()) == 1 and next(iter(x.devices())).platform == "cpu"
            and x.is_ready()):
        return np.asarray(x)
    return None


def _like(out: np.ndarray, x) -> jax.Array | np.ndarray:
    """``out`` (NumPy) where ``x`` is: NumPy stays NumPy, a device array's device."""
    if isinstance(x, np.ndarray):
        return out
    # device_put, not jnp.asarray: that compiles a copy program for each new shape.
    return jax.device_put(out, x.sharding) if x.committed else jax.device_put(out)


def pad_rows(x: jax.Array, rows: int, fill) -> jax.Array:
    """``x`` with rows of ``fill`` appended up to ``rows`` (traced: a concatenation,
    differentiable). Computed arrays in host memory are padded by NumPy (eager padding
    by XLA would compile two small programs for each new shape); others, such as a
    query's answers still being computed, by XLA, which keeps the call asynchronous."""
    if rows == x.shape[0]:
        return x
    host = _host_view(x)
    if host is not None:
        filler = np.full((rows - host.shape[0],) + host.shape[1:], fill, host.dtype)
        return _like(np.concatenate([host, filler]), x)
    filler = jnp.full((rows - x.shape[0],) + x.shape[1:], fill, x.dtype)
    return jnp.concatenate([x, filler])


def row_range(x: jax.Array, start: int, stop: int) -> jax.Array:
    """``x[start:stop]``; for computed arrays in host memory a copy by NumPy (eager
    slicing by XLA compiles a program for each new shape), as :func:`pad_rows`."""
    if start == 0 and stop >= x.shape[0]:
        return x
    host = _host_view(x)
    if host is not None:
        return _like(np.ascontiguousarray(host[start:stop]), x)
    return x[start:stop]


def joined_rows(parts: list, count: int) -> jax.Array:
    """The first ``count`` rows of ``parts`` one after another (by NumPy where every
    part is a computed array in host memory, as :func:`pad_rows`)."""
    hosts = [_host_view(x) for x in parts]
    if all(h is not None for h in hosts):
        return _like(np.concatenate(hosts)[:count], parts[0])
    return jnp.concatenate(parts)[:count]


def pad_rows_with_last(x: jax.Array, rows: int) -> jax.Array:
    """``x`` with its last row repeated up to ``rows`` rows; a NumPy ``x`` stays on the
    host (one transfer to the device, when a program takes it), and computed arrays in
    host memory are padded by NumPy (as :func:`pad_rows`)."""
    if rows == x.shape[0]:
        return x
    host = _host_view(x)
    if host is not None:
        return _like(np.concatenate([host, np.repeat(host[-1:], rows - host.shape[0], axis=0)]), x)
    return jnp.concatenate([x, jnp.repeat(x[-1:], rows - x.shape[0], axis=0)])
