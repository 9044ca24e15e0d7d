"""Render a depth image from a camera calibration (intrinsics K, extrinsic), as a depth
camera would see the scene.

The calibration is in the OpenCV / Open3D convention: ``K`` in pixels, ``extrinsic``
the 4x4 world-to-camera transform with camera axes x right, y down, z forward;
``jc.Camera.from_intrinsics`` gives the same rays as Open3D's
``RaycastingScene.create_rays_pinhole``. Depth is measured along the optical axis (z in
the camera frame, what depth sensors report), not along the ray.

    python examples/depth_from_calibration.py                 # 640 x 480
    python examples/depth_from_calibration.py --width 64 --height 48 --out /some/folder

Writes ``depth.png`` (16-bit, millimetres, 0 = no return: the format of RealSense,
Kinect and Open3D depth images) and ``depth_preview.png`` (8-bit, near bright) to
``--out`` (default: ``examples/output/depth_from_calibration``).
"""

from __future__ import annotations

import argparse
import os
import time

import jax.numpy as jnp
import numpy as np
import trimesh
from PIL import Image

import jaxcast as jc

#: Default ``--out``: ``examples/output/depth_from_calibration`` next to this file (git-ignored).
OUTPUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "output", "depth_from_calibration")


def calibration(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """A 60-degree (horizontal) camera 1.6 m from Spot, looking slightly down."""
    fx = fy = (width / 2) / np.tan(np.deg2rad(60.0) / 2)
    K = np.array([[fx, 0.0, width / 2], [0.0, fy, height / 2], [0.0, 0.0, 1.0]])
    eye, target = np.array([1.0, 0.7, -1.2]), np.array([0.0, 0.1, 0.0])
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])  # rows: camera axes in world coordinates
    extrinsic = np.eye(4)
    extrinsic[:3, :3], extrinsic[:3, 3] = R, -R @ eye
    return K, extrinsic


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=640, help="pixels (default: %(default)s)")
    parser.add_argument("--height", type=int, default=480, help="pixels (default: %(default)s)")
    parser.add_argument("--out", default=OUTPUT, help="folder to write into (default: %(default)s)")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)

    spot = jc.data.load("spot")
    floor = trimesh.creation.box((4.0, 0.02, 4.0))
    floor.apply_translation((0.0, float(np.asarray(spot.vertices)[:, 1].min()) - 0.01, 0.0))
    bvh = jc.BVH.build([spot, jc.Mesh.from_trimesh(floor)])

    K, extrinsic = calibration(args.width, args.height)
    cam = jc.Camera.from_intrinsics(K, extrinsic, args.width, args.height)
    rays = cam.rays()
    t0 = time.perf_counter()
    hits = jc.closest_hit(bvh, rays)
    t = np.asarray(hits.t)
    cast_s = time.perf_counter() - t0
    # z-depth: the distance along the ray times the cosine to the optical axis.
    forward = np.asarray(cam.rotation)[:, 2]
    z = t * (np.asarray(rays.directions) @ forward)
    z = z.reshape(args.height, args.width)
    hit = np.isfinite(z)
    millimetres = np.where(hit, np.round(z * 1000), 0).clip(0, 65535).astype(np.uint16)
    depth_png = os.path.join(args.out, "depth.png")
    Image.fromarray(millimetres).save(depth_png)
    lo, hi = (z[hit].min(), z[hit].max()) if hit.any() else (0.0, 1.0)
    preview = np.where(hit, 255 * (1 - 0.85 * (z - lo) / max(hi - lo, 1e-9)), 0).astype(np.uint8)
    preview_png = os.path.join(args.out, "depth_preview.png")
    Image.fromarray(preview).save(preview_png)
    spot_pixels = int(jnp.sum(hits.geom == 0))
    print(f"{args.width}x{args.height} depth in {cast_s:.2f} s (compile included); "
          f"{100 * hit.mean():.1f}% of pixels see something, {spot_pixels} see Spot; "
          f"depth {lo:.3f} to {hi:.3f} m -> {depth_png}, {preview_png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
