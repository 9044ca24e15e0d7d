"""``jaxcast`` command line: ``jaxcast render [MESH] --output image.png``."""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

TILE_RAYS = 1 << 16  # most rays per call; tiles of one image share a compiled program
BUILTIN_VIEW = (-1.0, 0.45, -0.8)  # Spot faces -z: a three-quarter view of her face


def _enable_compilation_cache() -> None:
    """Reuse compiled programs across runs (JAX's persistent cache)."""
    import jax

    cache = os.environ.get("JAXCAST_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "jaxcast", "jax")
    try:
        os.makedirs(cache, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    except (OSError, AttributeError):  # read-only home or an older JAX: run uncached
        pass


def _frame(mesh, width: int, height: int, fov_deg: float, view: tuple[float, float, float]):
    import jaxcast as jc

    lo, hi = mesh.bounds()
    center = (lo + hi) / 2
    radius = float(np.max(np.linalg.norm(np.asarray(mesh.vertices) - center, axis=1)))
    view_dir = np.asarray(view, np.float64)
    view_dir /= np.linalg.norm(view_dir)
    fov = np.deg2rad(min(fov_deg, fov_deg * width / height))
    distance = radius / np.sin(fov / 2) * 1.05
    return jc.Camera.look_at(center + view_dir * distance, center, up=(0, 1, 0),
                             fov_deg=fov_deg, width=width, height=height)


class _Progress:
    """A one-line progress bar on stderr, only for renders that take a while."""

    def __init__(self, total: int, label: str, stream=sys.stderr, after_s: float = 1.0):
        self.total, self.label, self.stream = total, label, stream
        self.start = time.perf_counter()
        self.after_s = after_s
        self.shown = False

    def update(self, done: int) -> None:
        elapsed = time.perf_counter() - self.start
        if not self.shown and elapsed < self.after_s and done < self.total:
            return
        if not self.shown and done >= self.total and elapsed < self.after_s:
            return
        self.shown = True
        frac = done / self.total
        bar = "#" * int(30 * frac)
        eta = elapsed / frac * (1 - frac) if frac > 0 else float("nan")
        self.stream.write(f"\r{self.label} [{bar:<30}] {100 * frac:5.1f}%  {elapsed:6.1f}s"
                          f"  eta {eta:5.1f}s")
        if done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def render(args: argparse.Namespace) -> int:
    import jax
    import jax.numpy as jnp
    from PIL import Image

    import jaxcast as jc
    from jaxcast.rays import make_rays
    from jaxcast.render.shading import face_normals, shade, to_uint8

    _enable_compilation_cache()
    path = args.mesh or jc.geometry.default_scene_path()
    mesh = jc.load(path)
    t0 = time.perf_counter()
    bvh = jc.BVH.build(mesh, leaf_size=args.leaf_size)
    build_s = time.perf_counter() - t0
    view = args.view or ((0.55, 0.35, 1.0) if args.mesh else BUILTIN_VIEW)
    cam = _frame(mesh, args.width, args.height, args.fov, tuple(view))
    rays = cam.rays()
    n = rays.count
    # Equal tiles of at most TILE_RAYS rays (multiples of 4096), the last one padded.
    tiles = -(-n // TILE_RAYS)
    tile = min(-(-(-(-n // tiles)) // 4096) * 4096, TILE_RAYS)

    @jax.jit
    def cast(origins, directions):
        hits = jc.closest_hit(bvh, make_rays(origins, directions), kernel=args.kernel)
        return hits

    progress = _Progress(n, "render")
    t_parts, prims = [], []
    t1 = time.perf_counter()
    first_s = None
    for start in range(0, n, tile):
        o = rays.origins[start:start + tile]
        d = rays.directions[start:start + tile]
        k = o.shape[0]
        if k < tile:  # pad the last tile: same shape, no recompile
            o = jnp.concatenate([o, jnp.broadcast_to(o[:1], (tile - k, 3))])
            d = jnp.concatenate([d, jnp.broadcast_to(d[:1], (tile - k, 3))])
        h = jax.block_until_ready(cast(o, d))
        t_parts.append(h.t[:k])
        prims.append(h.prim[:k])
        progress.update(min(start + tile, n))
        first_s = first_s if first_s is not None else time.perf_counter() - t1
    cast_s = time.perf_counter() - t1
    t = jnp.concatenate(t_parts)
    prim = jnp.concatenate(prims)
    hits = jc.Hits(t=t, prim=prim, u=jnp.zeros_like(t), v=jnp.zeros_like(t))
    rgb = shade(hits, rays.directions, face_normals(bvh), args.mode)
    image = to_uint8(np.asarray(rgb).reshape(args.height, args.width, 3))
    out_dir = os.path.dirname(os.path.abspath(args.output))
    os.makedirs(out_dir, exist_ok=True)
    Image.fromarray(image).save(args.output)
    hit_fraction = float(jnp.mean(prim >= 0))
    print(f"{os.path.basename(path)}: {mesh.num_faces} triangles, BVH built in {build_s:.2f} s; "
          f"{n} rays ({100 * hit_fraction:.1f}% hit) in {cast_s:.2f} s, of which the first "
          f"tile of {tile} rays took {first_s:.2f} s including compilation -> {args.output}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="jaxcast", description="Ray casting in JAX.")
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render a mesh (or the built-in scene) to a PNG")
    r.add_argument("mesh", nargs="?", help="mesh file trimesh can read (default: built-in Spot)")
    r.add_argument("--width", type=int, default=640)
    r.add_argument("--height", type=int, default=480)
    r.add_argument("--output", "-o", default="render.png", help="PNG file to write")
    r.add_argument("--mode", choices=["shaded", "normals", "depth"], default="shaded")
    r.add_argument("--kernel", choices=["watertight", "moller"], default="watertight")
    r.add_argument("--fov", type=float, default=40.0, help="vertical field of view, degrees")
    r.add_argument("--view", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="direction from the mesh centre to the camera (default 0.55 0.35 1)")
    r.add_argument("--leaf-size", type=int, default=4)
    args = parser.parse_args(argv)
    if args.width < 1 or args.height < 1:
        parser.error("--width and --height must be positive")
    if not 0 < args.fov < 180:
        parser.error("--fov must lie in (0, 180)")
    if not args.output.lower().endswith(".png"):
        parser.error("--output must be a .png file")
    if args.mesh is not None and not os.path.exists(args.mesh):
        parser.error(f"mesh file not found: {args.mesh}")
    if args.command == "render":
        return render(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
