"""``jaxcast`` command line: ``jaxcast render [MESH] --output image.png``."""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from tqdm import tqdm

TILE_RAYS = 1 << 16  # most rays per call; tiles of one image share a compiled program
BUILTIN_VIEW = (-1.0, 0.45, -0.8)  # Spot faces -z: a three-quarter view of her face
#: ``--mode depth`` writes grey level 255 at the nearest hit and 38 (255 x 0.15) at the
#: farthest, linear in the distance between; pixels that hit nothing are black.
DEPTH_BACKGROUND = (0.0, 0.0, 0.0)
#: ``--mode normals`` writes ``255 x (0.5 + 0.5 n)`` per channel; no hit is black (no
#: unit normal maps there).
NORMALS_BACKGROUND = (0.0, 0.0, 0.0)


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


def _mirror_ground(mesh, scale: float = 3.0):
    """A square of two triangles just under ``mesh``, ``scale`` times its radius wide."""
    import jaxcast as jc

    lo, hi = mesh.bounds()
    center = (lo + hi) / 2
    half = scale * float(np.max(hi - lo))
    y = lo[1] - 1e-3 * float(np.max(hi - lo))
    x0, x1, z0, z1 = center[0] - half, center[0] + half, center[2] - half, center[2] + half
    vertices = np.array([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]])
    return jc.Mesh(vertices, np.array([[0, 2, 1], [0, 3, 2]]))


def _lights(args, mesh, cam):
    """``--light`` positions (default: one key light above and beside the camera)."""
    import jaxcast as jc

    lo, hi = mesh.bounds()
    center = (lo + hi) / 2
    positions = [np.asarray(p, np.float64) for p in (args.light or [])]
    if not positions:
        eye = np.asarray(cam.eye, np.float64)
        up = -np.asarray(cam.rotation, np.float64)[:, 1]  # camera y points down
        right = np.asarray(cam.rotation, np.float64)[:, 0]
        span = np.linalg.norm(eye - center)
        positions = [eye + 0.6 * span * up - 0.4 * span * right]
    lights = []
    for p in positions:
        # Default intensity: irradiance about 0.7 at the scene centre (inverse square).
        intensity = args.intensity if args.intensity is not None else 0.7 * float(np.sum((p - center) ** 2))
        lights.append(jc.PointLight(p, intensity, shadows=args.shadows))
    return lights


def _build_scene(args: argparse.Namespace):
    """The mesh, camera and :class:`jaxcast.Scene` the arguments ask for, and the
    seconds the scene (its BVH) took to build."""
    import jaxcast as jc

    path = args.mesh or jc.geometry.default_scene_path()
    mesh = jc.load(path)
    view = args.view or ((0.55, 0.35, 1.0) if args.mesh else BUILTIN_VIEW)
    cam = _frame(mesh, args.width, args.height, args.fov, tuple(view))
    meshes, materials = [mesh], [jc.Material((0.85, 0.80, 0.72))]
    if args.mirror:
        meshes.append(_mirror_ground(mesh))
        materials.append(jc.Material((0.5, 0.5, 0.5), mirror=0.6))
    # Normals and depth need only primary visibility: a scene without effects.
    shaded = args.mode == "shaded"
    t0 = time.perf_counter()
    scene = jc.Scene(meshes, materials=materials, leaf_size=args.leaf_size,
                     lights=_lights(args, mesh, cam) if shaded else (),
                     ambient_occlusion=args.ao if shaded else None,
                     ambient=0.15 if shaded else None, kernel=args.kernel)
    return path, mesh, cam, scene, time.perf_counter() - t0


def _render_tiles(scene, rays, profile: bool):
    """Render ``rays`` in equal tiles of at most :data:`TILE_RAYS` (one compiled
    program): ``(color, depth, normal)`` per ray, rays traced and seconds per effect,
    the seconds of the first tile and the tile size."""
    import jax
    import jax.numpy as jnp

    from jaxcast._shapes import chunk_rows
    from jaxcast.rays import EMPTY_TMAX, EMPTY_TMIN, unchecked_rays
    from jaxcast.renderer.effects import EFFECTS, render_rays

    n = rays.count
    # Equal tiles, the last one padded with empty rays (tmin > tmax: they miss at once
    # and spawn nothing).
    tile = chunk_rows(n, TILE_RAYS)
    # Shown on stderr only when the render outlasts a second (and stderr is a terminal
    # or a log: tqdm's own rules).
    progress = tqdm(total=n, desc="render", unit="ray", unit_scale=True, delay=1.0,
                    file=sys.stderr, leave=True, dynamic_ncols=True)
    parts: list = []
    counts = {e: 0 for e in EFFECTS}
    seconds: dict = {}
    t1 = time.perf_counter()
    first_s = None
    for start in range(0, n, tile):
        o = rays.origins[start:start + tile]
        d = rays.directions[start:start + tile]
        k = o.shape[0]
        live = jnp.arange(tile) < k
        if k < tile:  # pad the last tile: same shape, no recompile
            o = jnp.concatenate([o, jnp.broadcast_to(o[:1], (tile - k, 3))])
            d = jnp.concatenate([d, jnp.broadcast_to(d[:1], (tile - k, 3))])
        batch = unchecked_rays(o, d, jnp.where(live, 0.0, EMPTY_TMIN), jnp.where(live, jnp.inf, EMPTY_TMAX))
        color, depth, normal, _, stats = render_rays(scene, batch, profile=profile)
        jax.block_until_ready(color)
        parts.append((color[:k], depth[:k], normal[:k]))
        for e in EFFECTS:
            counts[e] += int(stats.rays[e])
        counts["primary"] -= tile - k
        for e, sec in stats.seconds.items():
            seconds[e] = seconds.get(e, 0.0) + sec
        progress.update(k)
        first_s = first_s if first_s is not None else time.perf_counter() - t1
    progress.close()
    color, depth, normal = (jnp.concatenate(x) for x in zip(*parts))
    return color, depth, normal, counts, seconds, first_s, tile


def linear_uint8(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1] to 8-bit levels ``round(255 v)``: no sRGB transfer curve."""
    return (np.clip(np.asarray(values, np.float64), 0, 1) * 255 + 0.5).astype(np.uint8)


def render(args: argparse.Namespace) -> int:
    import jax.numpy as jnp
    from PIL import Image

    from jaxcast.renderer.shading import depth_colors, normal_colors, to_uint8

    path, mesh, cam, scene, build_s = _build_scene(args)
    rays = cam.rays()
    n = rays.count
    t1 = time.perf_counter()
    color, depth, normal, counts, seconds, first_s, tile = _render_tiles(scene, rays, args.stats)
    cast_s = time.perf_counter() - t1
    hit = jnp.isfinite(depth)
    if args.mode == "shaded":
        image = to_uint8(np.asarray(color).reshape(args.height, args.width, 3))
    else:
        # Normals and depth are data, not light: written linearly, without sRGB.
        if args.mode == "normals":
            color = normal_colors(normal, hit, NORMALS_BACKGROUND)
        else:
            color = depth_colors(depth, hit, DEPTH_BACKGROUND)
        image = linear_uint8(np.asarray(color).reshape(args.height, args.width, 3))
    out_dir = os.path.dirname(os.path.abspath(args.output))
    os.makedirs(out_dir, exist_ok=True)
    Image.fromarray(image).save(args.output)
    hit_fraction = float(jnp.mean(hit))
    print(f"{os.path.basename(path)}: {mesh.num_faces} triangles, scene and BVH built in "
          f"{build_s:.2f} s; {n} pixels ({100 * hit_fraction:.1f}% hit) in {cast_s:.2f} s, of "
          f"which the first tile of {tile} rays took {first_s:.2f} s including compilation "
          f"-> {args.output}")
    if args.stats:
        print(f"effects: {scene.effects}")
        print("effect       rays traced    seconds (first tile includes compilation)")
        for e in ("primary", "lights", "shadow", "ao", "reflection"):
            rays_e = counts.get(e)
            print(f"{e:<12} {'-' if rays_e is None else rays_e:>11}    {seconds.get(e, 0.0):8.3f}")
    return 0


RENDER_DESCRIPTION = """\
Render a mesh (default: the built-in Spot) to a PNG file, one ray per pixel through
a pinhole camera that frames the whole mesh. The first run compiles the renderer's
programs (a few seconds); they are kept in JAX's persistent compilation cache
($JAXCAST_CACHE_DIR, default ~/.cache/jaxcast/jax; JAXCAST_CACHE_DIR=off disables it),
so later runs at the same image size reuse them instead of compiling again.

modes (--mode):
  shaded   Lambert shading with point lights, shadows, optional ambient occlusion
           and mirror ground; 8-bit sRGB.
  normals  the hit's shading normal n as 255 * (0.5 + 0.5 n) per channel, linear
           (no sRGB curve); pixels that hit nothing are black.
  depth    distance from the eye, linear grey (no sRGB curve): 255 at the nearest
           hit down to 38 at the farthest; pixels that hit nothing are black (0).

Writes the PNG to --output (default ./render.png; folders are created) and prints
one line of timings to stdout; a progress bar goes to stderr for renders that take
more than a second."""


def build_parser() -> argparse.ArgumentParser:
    """The ``jaxcast`` command's argument parser (``render`` is its one command)."""
    parser = argparse.ArgumentParser(
        prog="jaxcast", description="Ray casting in JAX: command-line tools.",
        epilog="Run 'jaxcast render --help' for the options of render.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="command")
    r = sub.add_parser("render", help="render a mesh (or the built-in scene) to a PNG file",
                       description=RENDER_DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("mesh", nargs="?",
                   help="mesh file trimesh can read (OBJ, PLY, STL, GLB, ...; .gz unpacked); "
                        "default: the built-in Spot (jaxcast.data.path('spot'))")
    r.add_argument("--output", "-o", default="render.png", metavar="FILE.png",
                   help="PNG file to write, its folder created if missing (default: %(default)s "
                        "in the current directory)")
    r.add_argument("--width", type=int, default=640, help="image width in pixels (default: %(default)s)")
    r.add_argument("--height", type=int, default=480, help="image height in pixels (default: %(default)s)")
    r.add_argument("--mode", choices=["shaded", "normals", "depth"], default="shaded",
                   help="what the pixels show, see 'modes' above (default: %(default)s)")
    r.add_argument("--kernel", choices=["watertight", "moller"], default="watertight",
                   help="ray/triangle test: watertight (no leaks through shared edges) or "
                        "Moller-Trumbore (default: %(default)s)")
    r.add_argument("--fov", type=float, default=40.0, metavar="DEGREES",
                   help="vertical field of view in degrees, in (0, 180) (default: %(default)s)")
    r.add_argument("--view", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                   help="direction from the mesh centre to the camera; the camera's up is +y "
                        "(default: 0.55 0.35 1 for a mesh file, -1 0.45 -0.8 for Spot)")
    r.add_argument("--leaf-size", type=int, default=4, metavar="N",
                   help="most triangles per BVH leaf (default: %(default)s)")
    r.add_argument("--light", type=float, nargs=3, action="append", metavar=("X", "Y", "Z"),
                   help="point light position in mesh coordinates, repeatable (default: one key "
                        "light above and to the left of the camera); shaded mode only")
    r.add_argument("--intensity", type=float, default=None,
                   help="intensity of every light (default: 0.7 x its squared distance to the "
                        "scene centre, an irradiance of about 0.7 there)")
    r.add_argument("--shadows", action=argparse.BooleanOptionalAction, default=True,
                   help="trace shadow rays toward each light (default: on)")
    r.add_argument("--ao", type=int, default=None, metavar="N",
                   help="ambient occlusion with N rays per visible point (default: off)")
    r.add_argument("--mirror", action="store_true",
                   help="add a mirror ground plane under the mesh (default: off)")
    r.add_argument("--stats", action="store_true",
                   help="also print rays traced and seconds per effect (default: off)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``jaxcast`` command with ``argv`` (default: ``sys.argv[1:]``).

    Returns the exit status (0 on success); bad arguments exit with status 2 and a
    message. JAX's configuration is left as it is: :func:`console_main`, the installed
    command, also enables the persistent compilation cache.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.width < 1 or args.height < 1:
        parser.error("--width and --height must be positive")
    if not 0 < args.fov < 180:
        parser.error("--fov must lie in (0, 180)")
    if args.ao is not None and args.ao < 1:
        parser.error("--ao must be a positive number of samples")
    if args.intensity is not None and not (np.isfinite(args.intensity) and args.intensity >= 0):
        parser.error("--intensity must be a finite number >= 0")
    if any(not np.all(np.isfinite(p)) for p in (args.light or [])):
        parser.error("--light must be three finite numbers")
    if not args.output.lower().endswith(".png"):
        parser.error("--output must be a .png file")
    if args.mesh is not None and not os.path.exists(args.mesh):
        parser.error(f"mesh file not found: {args.mesh}")
    if args.command == "render":
        return render(args)
    return 2


def console_main() -> int:
    """The ``jaxcast`` command: :func:`main` with JAX's persistent compilation cache on
    (:func:`jaxcast.enable_compilation_cache`)."""
    from jaxcast.compilation import enable_compilation_cache

    enable_compilation_cache()
    return main()


if __name__ == "__main__":
    sys.exit(console_main())
