"""Scan a small room with a spinning LiDAR and save the point cloud.

A closed box room holds a table-sized box, a pillar and Spot (the built-in mesh); one
BVH is built over the list of meshes, so every return knows which mesh it hit
(``scan.hits.geom``). A 32-beam sensor (elevations -25 to +15 degrees, like a
VLP-32) spins 1024 azimuth steps with 1 cm range noise and 2 % dropout, at three poses
scanned in one ``vmap``-ed call.

    python examples/lidar_scan.py                       # 32 x 1024 beams, three poses
    python examples/lidar_scan.py --beams 4 --azimuths 32 --out /some/folder

Writes ``lidar_scan.ply`` (world-frame points of all poses, coloured by intensity, via
trimesh) and ``lidar_scan.png`` (the first pose's range image over a top view of the
cloud) to ``--out`` (default: ``examples/output/lidar_scan``).
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from PIL import Image

import jaxcast as jc

ROOM = (10.0, 8.0, 3.0)  # metres; z is up (REP 103)
#: Default ``--out``: ``examples/output/lidar_scan`` next to this file (git-ignored).
OUTPUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "output", "lidar_scan")


def make_meshes() -> list[jc.Mesh]:
    room = trimesh.creation.box(ROOM)
    room.apply_translation((0, 0, ROOM[2] / 2))
    table = trimesh.creation.box((1.6, 0.9, 0.75))
    table.apply_translation((2.0, 1.5, 0.375))
    pillar = trimesh.creation.cylinder(radius=0.3, height=ROOM[2], sections=32)
    pillar.apply_translation((-2.5, -1.5, ROOM[2] / 2))
    spot = jc.data.load("spot")
    # Spot is y-up and about 1 unit tall: stand her up (y -> z) at 0.8 m, on the floor.
    v = np.asarray(spot.vertices, np.float64)[:, [2, 0, 1]] * 0.8
    v += np.array([1.0, -2.0, 0.0]) - [0, 0, v[:, 2].min()]
    return [jc.Mesh.from_trimesh(room), jc.Mesh.from_trimesh(table),
            jc.Mesh.from_trimesh(pillar), jc.Mesh(v, spot.faces)]


def colormap(x: np.ndarray) -> np.ndarray:
    """[0, 1] -> RGB uint8, a small perceptual ramp (dark blue, teal, yellow)."""
    stops = np.array([[0.07, 0.04, 0.25], [0.13, 0.45, 0.55], [0.35, 0.75, 0.4], [0.99, 0.9, 0.15]])
    x = np.clip(x, 0, 1) * (len(stops) - 1)
    i = np.minimum(x.astype(int), len(stops) - 2)
    f = (x - i)[..., None]
    return ((stops[i] * (1 - f) + stops[i + 1] * f) * 255).astype(np.uint8)


def picture(image: np.ndarray, points: np.ndarray, values: np.ndarray, width: int) -> Image.Image:
    """The range image (stretched to ``width``) above a top view of ``points``."""
    finite = np.isfinite(image)
    lo, hi = (np.min(image[finite]), np.max(image[finite])) if finite.any() else (0.0, 1.0)
    rows = colormap((image - lo) / max(hi - lo, 1e-9))
    rows[~finite] = 0
    scale = max(1, width // image.shape[1])
    rows = np.repeat(np.repeat(rows, max(2, scale), axis=0), scale, axis=1)
    w = rows.shape[1]
    h = int(w * ROOM[1] / ROOM[0])
    top = np.full((h, w, 3), 16, np.uint8)
    ix = ((points[:, 0] / ROOM[0] + 0.5) * (w - 1)).round().astype(int)
    iy = ((0.5 - points[:, 1] / ROOM[1]) * (h - 1)).round().astype(int)
    ok = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    order = np.argsort(values[ok])  # bright (close, head-on) returns drawn last
    top[iy[ok][order], ix[ok][order]] = colormap(values[ok][order])
    return Image.fromarray(np.concatenate([rows, np.full((4, w, 3), 255, np.uint8), top]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--beams", type=int, default=32, help="lasers, -25 to +15 degrees (default: %(default)s)")
    parser.add_argument("--azimuths", type=int, default=1024, help="steps per turn (default: %(default)s)")
    parser.add_argument("--max-range", type=float, default=12.0, help="metres (default: %(default)s)")
    parser.add_argument("--out", default=OUTPUT, help="folder to write into (default: %(default)s)")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)

    meshes = make_meshes()
    t0 = time.perf_counter()
    bvh = jc.BVH.build(meshes)
    build_s = time.perf_counter() - t0
    lidar = jc.Lidar.spinning(position=(0.0, 0.0, 1.7),
                              elevations_deg=np.linspace(-25.0, 15.0, args.beams),
                              azimuth_count=args.azimuths, max_range=args.max_range,
                              min_range=0.3)
    poses = jnp.array([[0.0, 0.0, 1.7], [-3.0, 2.0, 1.2], [3.5, -2.5, 2.0]])
    keys = jax.random.split(jax.random.PRNGKey(0), poses.shape[0])
    albedo = jnp.array([0.5, 0.8, 0.3, 0.9])  # one per mesh: walls, table, pillar, Spot

    @jax.jit
    def scan_all(poses, keys):
        def one(pose, key):
            sensor = lidar.at(pose)
            result = jc.scan(bvh, sensor, key, range_noise=0.01, dropout=0.02, albedo=albedo)
            points, returned = jc.point_cloud(sensor, result, frame="world")
            return jc.range_image(sensor, result), points, returned, result.intensity, result.hits.geom
        return jax.vmap(one)(poses, keys)

    t1 = time.perf_counter()
    images, points, returned, power, geom = jax.block_until_ready(scan_all(poses, keys))
    scan_s = time.perf_counter() - t1
    points, returned = np.asarray(points).reshape(-1, 3), np.asarray(returned).reshape(-1)
    power = np.asarray(power).reshape(-1)
    # Intensity falls with range squared: show its logarithm, normalized.
    shade = np.log10(np.maximum(power[returned], 1e-9))
    shade = (shade - shade.min()) / max(shade.max() - shade.min(), 1e-9)
    cloud = trimesh.PointCloud(points[returned], colors=colormap(shade))
    ply = os.path.join(args.out, "lidar_scan.ply")
    cloud.export(ply)
    png = os.path.join(args.out, "lidar_scan.png")
    picture(np.asarray(images[0]), points[returned], shade, width=1024).save(png)
    hits_per_mesh = np.bincount(np.asarray(geom).reshape(-1)[returned], minlength=len(meshes))
    print(f"{sum(m.num_faces for m in meshes)} triangles in {len(meshes)} meshes, BVH in "
          f"{build_s:.2f} s; {poses.shape[0]} poses x {lidar.count} beams in {scan_s:.2f} s "
          f"(compile included): {int(returned.sum())} returns (walls, table, pillar, Spot: "
          f"{hits_per_mesh.tolist()}) -> {ply}, {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
