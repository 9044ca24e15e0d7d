"""How queries are dispatched: per-accelerator traversal views kept while the
accelerator lives, eager batches split over the machine's cores, and per-device
execution of rays sharded along the ray axis.

An eager (concrete) batch on one device of at least ``2 * MIN_ROWS_PER_THREAD`` rows
is cut into equal slices, one per core (:func:`num_threads`), run from as many threads
at once: XLA's CPU runtime otherwise keeps about one core busy per program. Inside a
caller's ``jit`` the query is one program; to use several cores there, split the
batch over host devices (``jax.config.update("jax_num_cpu_devices", n)`` before JAX
starts) and shard it along its leading axis.

Sharded rays run under ``shard_map``: each device traverses its own rays with the
accelerator's traversal arrays replicated (once per accelerator and mesh), and results
come back sharded the same way. On one process the rays are dealt round-robin over the
devices first, so each device gets its share of the busy part of an image.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import os
import weakref
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Iterator

import jax
import numpy as np

from .._checks import check_int
from .._shapes import batch_bucket, joined_rows, pad_rows_with_last, row_range
from ..accel.base import Accelerator

__all__ = ["dispatch", "traversal_view", "is_traced", "kept_while_alive", "num_threads", "thread_pool", "side_by_side", "show_progress",
           "MIN_ROWS_PER_THREAD"]

# Fewest rows a thread is given: a slice should fill the lane pool many times over.
MIN_ROWS_PER_THREAD = 1 << 14


def _batch_sharding(batch: Any):
    """``(mesh, axis)`` when a batch (rays, or points: a pytree whose leaves share the
    leading axis ``N``) is split over several devices along that axis by a
    ``NamedSharding`` (and evenly divisible), else None.

    Concrete arrays tell their sharding directly. Traced ones (inside a caller's
    ``jit`` or ``grad``) carry it in their type only on a mesh with ``Explicit`` axes;
    there the mesh is abstract, and the query must go through ``shard_map``, since
    XLA will not partition its gathers implicitly. Traced rays on ``Auto`` axes run as
    one program that XLA partitions.
    """
    x = jax.tree_util.tree_leaves(batch)[0]
    if not isinstance(x, jax.Array):
        return None  # NumPy input: on the default device
    sharding = jax.typeof(x).sharding if isinstance(x, jax.core.Tracer) else x.sharding
    if not isinstance(sharding, jax.sharding.NamedSharding) or sharding.mesh.size < 2:
        return None
    spec = tuple(sharding.spec) + (None,) * 2
    axis = spec[0]
    if axis is None or any(a is not None for a in spec[1:2]):
        return None
    names = axis if isinstance(axis, tuple) else (axis,)
    shards = int(np.prod([sharding.mesh.shape[a] for a in names]))
    if shards < 2 or x.shape[0] % shards:
        return None
    return sharding.mesh, axis


def is_traced(tree: Any) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def kept_while_alive(cache: dict, accel: Any, key: Any, make) -> Any:
    """``make()``, computed once per ``key`` and kept until ``accel`` is collected."""
    value = cache.get(key)
    if value is None:
        value = make()
        cache[key] = value
        weakref.finalize(accel, cache.pop, key, None)
    return value


_VIEWS: dict[int, Any] = {}


def traversal_view(accel: Any) -> Any:
    """What the jitted queries receive: the accelerator's padded traversal arrays when it
    offers them (so similar meshes share compiled programs), else the accelerator.

    Views of concrete accelerators are kept while the accelerator lives, so repeated
    queries do not pay for the padding copy again.
    """
    if type(accel).traversal_view is Accelerator.traversal_view:
        return accel  # the default view is the accelerator itself: nothing to keep
    make = accel.traversal_view
    if is_traced(accel):
        return make()

    def concrete_view():
        # Concrete arrays even while a caller's jit traces (the accelerator is then a
        # closed-over constant): a traced view must not outlive the trace.
        with jax.ensure_compile_time_eval():
            return make()

    return kept_while_alive(_VIEWS, accel, id(accel), concrete_view)


def _edge_padded(batch: Any, size: int) -> Any:
    """``batch`` with its last row repeated up to ``size`` rows (every leaf)."""
    return jax.tree_util.tree_map(lambda x: pad_rows_with_last(x, size), batch)


def dispatch(impl, accel: Any, batch: Any, *, pad=_edge_padded, **static) -> Any:
    """``impl(view, batch, **static)``, per device when the batch (rays or points) is
    sharded along its leading axis.

    Sharded batches run under ``shard_map``: each device traverses its own part with the
    accelerator replicated, and results come back sharded the same way. Anything else
    (one device, or values inside a caller's ``jit``) runs as one program. A concrete
    batch on one device is padded to :func:`jaxcast._shapes.batch_bucket` rows by
    ``pad(batch, size)`` (its last row repeated, unless the query passes cheaper
    filler) and the results cut back, so eager calls of nearby sizes do not each
    compile.
    """
    original, accel = accel, traversal_view(accel)
    split = _batch_sharding(batch)
    if split is None:
        count = jax.tree_util.tree_leaves(batch)[0].shape[0]
        if is_traced(batch):
            return impl(accel, batch, **static)
        piece = _PROGRESS_ROWS.get()
        if piece is not None and count > piece:
            return _in_pieces(impl, accel, batch, pad, piece, static)
        return _on_one_device(impl, accel, batch, pad, static)
    mesh, axis = split
    count = jax.tree_util.tree_leaves(batch)[0].shape[0]
    if not isinstance(mesh, jax.sharding.AbstractMesh):
        # Leaves the caller did not split (a broadcast max_distance, say) join the
        # batch's sharding: shard_map takes every leaf split the same way.
        batch = jax.tree_util.tree_map(
            lambda x: _placed(x, _split_rows(mesh, axis, x.ndim), mesh), batch)
    fn = _sharded_query(impl, mesh, axis, tuple(sorted(static.items())), count)
    if isinstance(mesh, jax.sharding.AbstractMesh):  # traced batch: shard_map replicates
        return fn(accel, batch)
    return fn(_replicated(original, accel, mesh), batch)


def _on_one_device(impl, accel: Any, batch: Any, pad, static: dict) -> Any:
    """A concrete batch on one device: split over threads when it is large, else padded
    to its size bucket."""
    count = jax.tree_util.tree_leaves(batch)[0].shape[0]
    # An accelerator traced by a caller's transformation (grad through refit) must
    # stay on the thread that traces it.
    threads = 1 if is_traced(accel) else min(num_threads(), count // MIN_ROWS_PER_THREAD)
    if threads > 1:
        return _threaded(impl, accel, batch, pad, threads, static)
    size = batch_bucket(count)
    if size == count:
        return impl(accel, batch, **static)
    out = impl(accel, pad(batch, size), **static)
    return jax.tree_util.tree_map(lambda x: row_range(x, 0, count), out)


# Rows per piece while :func:`show_progress` is in effect (None: no progress shown).
_PROGRESS_ROWS: contextvars.ContextVar = contextvars.ContextVar("jaxcast_progress_rows", default=None)


@contextlib.contextmanager
def show_progress(rows: int = 1 << 20) -> Iterator[None]:
    """``with jc.show_progress(): ...``: eager queries of more than ``rows`` rays or
    points show a progress bar (tqdm, on stderr) while they run.

    Such a batch runs in pieces of ``rows`` (each split over the cores as usual, all
    pieces sharing one compiled program) instead of at once, so the bar advances per
    piece; answers are those of one call (the same triangles and decisions; values to
    within the rounding of another batch size). Batches inside a caller's ``jit``, sharded
    batches and builds show nothing. ``rows``: at least 1 (``ValueError`` otherwise).
    """
    token = _PROGRESS_ROWS.set(check_int("rows", rows))
    try:
        yield
    finally:
        _PROGRESS_ROWS.reset(token)


def _in_pieces(impl, accel: Any, batch: Any, pad, piece: int, static: dict) -> Any:
    """``impl`` over consecutive pieces of ``piece`` rows of a concrete batch, with a
    progress bar; results joined in row order."""
    from tqdm import tqdm

    count = jax.tree_util.tree_leaves(batch)[0].shape[0]
    outs = []
    with tqdm(total=count, unit="row", unit_scale=True, desc="jaxcast", leave=False) as bar:
        for start in range(0, count, piece):
            part = jax.tree_util.tree_map(lambda x: row_range(x, start, start + piece), batch)
            rows = jax.tree_util.tree_leaves(part)[0].shape[0]
            if rows < piece:  # the last piece runs in the others' program
                out = _on_one_device(impl, accel, pad(part, piece), pad, static)
                out = jax.tree_util.tree_map(lambda x: row_range(x, 0, rows), out)
            else:
                out = _on_one_device(impl, accel, part, pad, static)
            outs.append(jax.block_until_ready(out))
            bar.update(rows)
    return jax.tree_util.tree_map(lambda *x: joined_rows(list(x), count), *outs)


def num_threads() -> int:
    """Threads an eager query on one device is split over: ``JAXCAST_NUM_THREADS`` if
    set, else the cores this process may run on."""
    value = os.environ.get("JAXCAST_NUM_THREADS")
    if value:
        return max(int(value), 1)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


_POOLS: dict[int, ThreadPoolExecutor] = {}  # by thread count, made on first use


def thread_pool(threads: int) -> ThreadPoolExecutor:
    """The process's executor of ``threads`` workers, made on first use and kept (the
    threads that run eager queries' slices side by side)."""
    pool = _POOLS.get(threads)
    if pool is None:
        pool = _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="jaxcast")
    return pool


def side_by_side(calls: list) -> list:
    """The results of zero-argument ``calls``, in order, run on up to
    :func:`num_threads` threads at once (XLA releases the GIL while a program runs).
    Each thread waits for its call's answers: calls left running asynchronously at
    times run one after the other (benchmarks/README.md, "Threads: waiting for each
    slice")."""
    def run(call):
        return jax.block_until_ready(call())

    threads = min(num_threads(), len(calls))
    if threads < 2:
        return [run(c) for c in calls]
    return list(thread_pool(threads).map(run, calls))


def _threaded(impl, accel: Any, batch: Any, pad, threads: int, static: dict) -> Any:
    """``impl`` over ``threads`` equal slices of a concrete batch (the last padded by
    ``pad``), one compiled program run from that many threads at once (XLA releases
    the GIL while a program runs), results joined in row order. Each row's answer does
    not depend on the others: the same triangles and decisions as one call, and the
    same values to within rounding (a program of another batch size may round the last
    bits differently, as between any two batch sizes). The call returns once the
    answers are computed (:func:`side_by_side`)."""
    count = jax.tree_util.tree_leaves(batch)[0].shape[0]
    size = batch_bucket(-(-count // threads))
    parts = []
    for start in range(0, count, size):
        part = jax.tree_util.tree_map(lambda x: row_range(x, start, start + size), batch)
        parts.append(pad(part, size) if count - start < size else part)
    outs = side_by_side([functools.partial(impl, accel, part, **static) for part in parts])
    return jax.tree_util.tree_map(lambda *x: joined_rows(list(x), count), *outs)


_REPLICAS: dict[tuple[int, Any], Any] = {}


def _single_process(mesh) -> bool:
    if isinstance(mesh, jax.sharding.AbstractMesh):  # no devices to ask
        return jax.process_count() == 1
    return all(d.process_index == jax.process_index() for d in mesh.devices.flat)


def _replicated(accel: Any, view: Any, mesh: Any) -> Any:
    """``view`` (the traversal arrays of ``accel``) on every device of ``mesh``.

    Kept while the accelerator lives, so repeated queries do not copy the arrays again.
    Built from each process's own copy, so it also works with ``mesh`` spanning several
    processes (every process must hold the same accelerator, as it does when each
    builds it from the same mesh).
    """
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    put = functools.partial(_placed, sharding=sharding, mesh=mesh)
    if is_traced(view):
        return jax.tree_util.tree_map(put, view)
    return kept_while_alive(_REPLICAS, accel, (id(accel), mesh),
                             lambda: jax.tree_util.tree_map(put, view))


def _split_rows(mesh: Any, axis: Any, ndim: int) -> jax.sharding.NamedSharding:
    """Rows (the leading axis) split over ``axis`` of ``mesh``, other axes whole."""
    return jax.sharding.NamedSharding(
        mesh, jax.sharding.PartitionSpec(axis, *(None,) * (ndim - 1)))


def _placed(x: Any, sharding: Any, mesh: Any) -> Any:
    """``x`` with ``sharding`` on ``mesh``: a sharding constraint on a tracer (inside a
    caller's jit), a copy of a concrete array placed otherwise. Across processes each
    process supplies its own copy's parts."""
    if isinstance(x, jax.core.Tracer):
        return jax.device_put(x, sharding)
    if not isinstance(x, jax.Array) or x.sharding.is_equivalent_to(sharding, x.ndim):
        return x
    if _single_process(mesh):
        return jax.device_put(x, sharding)
    host = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda index: host[index])


@functools.lru_cache(maxsize=64)
def _sharded_query(impl, mesh, axis, static: tuple, count: int):
    """One jitted ``shard_map`` of a query per (query, mesh, axis, static arguments,
    ray count).

    On a mesh of this process's devices, rays are dealt out round-robin before tracing:
    device ``r`` of ``k`` traces rays ``r, r + k, r + 2k, ...`` of every shard, and the
    results go back to where their rays came from. A shard of an image would otherwise
    hold, say, all of its top rows; where those hit more than the bottom rows, one
    device traces on while the others idle. Dealing costs two ``all_to_all``
    exchanges, the rays and the results (measured in benchmarks/README.md).
    """
    P = jax.sharding.PartitionSpec
    kwargs = dict(static)
    names = axis if isinstance(axis, tuple) else (axis,)
    k = int(np.prod([mesh.shape[a] for a in names]))
    # Every shard must split into k equal hands. Across processes the exchange goes over
    # the network: with two processes on this machine it cost more than it gained.
    deal = count % (k * k) == 0 and _single_process(mesh)

    def exchange(x):
        # (B, ...) -> (k, B/k, ...): part j goes to device j; what comes back is stacked
        # by sender.
        x = x.reshape((k, x.shape[0] // k) + x.shape[1:])
        return jax.lax.all_to_all(x, axis, 0, 0, tiled=True).reshape((-1,) + x.shape[2:])

    def dealt(x):  # rows q*k + r of each shard go to device r
        b = x.shape[0]
        return exchange(x.reshape((b // k, k) + x.shape[1:]).swapaxes(0, 1).reshape(x.shape))

    def undealt(x):  # inverse of dealt
        b = x.shape[0]
        return exchange(x).reshape((k, b // k) + x.shape[1:]).swapaxes(0, 1).reshape(x.shape)

    def per_device(accel, rays):
        if not deal:
            return impl(accel, rays, **kwargs)
        out = impl(accel, jax.tree_util.tree_map(dealt, rays), **kwargs)
        return jax.tree_util.tree_map(undealt, out)

    def run(accel, rays):
        if isinstance(mesh, jax.sharding.AbstractMesh):
            # Traced rays whose parts are placed differently (say, sharded origins and
            # closed-over directions) are brought to the ray-axis sharding first.
            rays = jax.tree_util.tree_map(
                lambda x: jax.sharding.reshard(x, _split_rows(mesh, axis, x.ndim)), rays)
        return jax.shard_map(
            per_device, mesh=mesh,
            in_specs=(jax.tree_util.tree_map(lambda _: P(), accel),
                      jax.tree_util.tree_map(lambda _: P(axis), rays)),
            out_specs=P(axis), check_vma=False)(accel, rays)

    return jax.jit(run)
