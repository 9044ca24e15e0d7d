"""Fit a mesh's pose, then a mesh's shape, to silhouettes: boundary gradients at work.

The target is Keenan Crane's Spot (the bundled mesh, scaled to unit size at the
origin) seen by ``--views`` cameras around it as alpha masks (``RenderResult.alpha``,
``spp=4`` jittered samples per pixel). An alpha mask is piecewise constant in the
vertices, so its ordinary derivative is zero: only the boundary (silhouette) terms of
``jc.render(..., edge_samples=N)`` move it.

1. **Pose from masks.** Translation (3), rotation (axis-angle, 3) and log-scale (1) of
   Spot, from a start whose mask IoU with the target is below 0.5, by Adam (optax) on
   ``mean((alpha - target_alpha)**2)`` over the views with ``edge_samples = H * W`` per
   view and a fresh key per step. The same fit with ``edge_samples=0`` stalls where it
   starts: its gradient is exactly zero.
2. **Shape from masks.** Per-vertex offsets of an icosphere (``subdivisions=3``) toward
   the target masks: the same silhouette loss plus ``--smooth * mean(|L v|^2)``, ``L``
   the uniform graph Laplacian of the mesh's edges.

    python examples/fit_silhouette.py                 # 64 x 64, 4 views, 100 + 100 + 100 steps: 75-90 s on 2 CPU cores
    python examples/fit_silhouette.py --size 32 --steps 60 --shape-steps 40 --views 2 --out /some/folder

Writes ``loss.png`` (loss and IoU curves of the three runs), ``views.png`` (per view:
target, pose start, pose fits with and without edge samples, sphere, shape fit) and
``summary.json`` (start / final IoU of each run, steps, wall times) and ``shape.ply``
(the deformed sphere) to ``--out`` (default: ``examples/output/fit_silhouette``).

IoU is the soft mask IoU ``sum(min(a, b)) / sum(max(a, b))``, averaged over the views,
of alphas rendered with the target's key (so the target's pose scores exactly 1).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import trimesh
from PIL import Image, ImageDraw

import jaxcast as jc

#: Default ``--out``: ``examples/output/fit_silhouette`` next to this file (git-ignored).
OUTPUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "output", "fit_silhouette")
SPP = 4
TARGET_KEY = 0  # seed of the target's (and every IoU evaluation's) pixel jitter


def spot_vertices_faces() -> tuple[np.ndarray, np.ndarray]:
    """The bundled Spot, its bounding box centred at the origin, largest side 1."""
    mesh = jc.data.load("spot")
    v = np.asarray(mesh.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    v = (v - 0.5 * (lo + hi)) / (hi - lo).max()
    return v.astype(np.float32), np.asarray(mesh.faces)


def make_cameras(n: int, size: int) -> list:
    """``n`` cameras around the origin (azimuths ``45 + 360 k / n`` degrees, elevations
    alternating 20 and 35 degrees), 2.2 units away."""
    cams = []
    for k in range(n):
        az = np.radians(45.0 + 360.0 * k / n)
        el = np.radians(20.0 if k % 2 == 0 else 35.0)
        eye = 2.2 * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
        cams.append(jc.Camera.look_at(eye, (0.0, 0.0, 0.0), fov_deg=40.0, width=size, height=size))
    return cams


def mask_scene(vertices: np.ndarray, faces: np.ndarray) -> jc.Scene:
    """White mesh on black, no lights: the image is the mask."""
    return jc.Scene([jc.Mesh(vertices, faces)], materials=[jc.Material((1.0, 1.0, 1.0))],
                    background=(0.0, 0.0, 0.0))


def render_alphas(scene: jc.Scene, cams: list, vertices, key, edge_samples: int) -> jax.Array:
    """``(views, H, W)`` alpha masks of ``scene`` with ``vertices``; one key per view."""
    moved = scene.refit(vertices)
    keys = jax.random.split(key, len(cams))
    return jnp.stack([jc.render(moved, cam, spp=SPP, key=k, edge_samples=edge_samples).alpha
                      for cam, k in zip(cams, keys)])


def soft_iou(a: jax.Array, b: jax.Array) -> jax.Array:
    """Per-view ``sum(min) / sum(max)`` of ``(views, H, W)`` masks."""
    return jnp.minimum(a, b).sum((1, 2)) / jnp.maximum(jnp.maximum(a, b).sum((1, 2)), 1e-12)


def rotation(w: jax.Array) -> jax.Array:
    """Rotation matrix of the axis-angle vector ``w`` (smooth at ``w = 0``)."""
    hat = jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    return jax.scipy.linalg.expm(hat)


def posed(v0: jax.Array, pose: dict) -> jax.Array:
    return jnp.exp(pose["log_scale"]) * v0 @ rotation(pose["rotation"]).T + pose["translation"]


def uniform_laplacian(faces: np.ndarray, n: int):
    """``L v = v - mean of v's neighbours`` (neighbours: the mesh's unique edges)."""
    edges = trimesh.geometry.faces_to_edges(faces)
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    i = jnp.asarray(np.concatenate([edges[:, 0], edges[:, 1]]))
    j = jnp.asarray(np.concatenate([edges[:, 1], edges[:, 0]]))
    degree = jnp.asarray(np.bincount(np.asarray(i), minlength=n), jnp.float32)[:, None]

    def apply(v):
        return v - jax.ops.segment_sum(v[j], i, num_segments=n) / degree

    return apply


def fit(loss_fn, iou_fn, params, *, steps: int, lr: float, every: int, name: str, seed: int):
    """Adam on ``loss_fn(params, key)`` with a fresh key per step; IoU every ``every``
    steps (and at the start and end). Returns params and the history."""
    opt = optax.adam(optax.cosine_decay_schedule(lr, steps, alpha=0.05))
    state = opt.init(params)

    @jax.jit
    def step(params, state, key):
        value, g = jax.value_and_grad(loss_fn)(params, key)
        updates, state = opt.update(g, state, params)
        gnorm = jnp.sqrt(sum(jnp.sum(x * x) for x in jax.tree_util.tree_leaves(g)))
        return optax.apply_updates(params, updates), state, value, gnorm

    history = {"loss": [], "iou_step": [0], "iou": [float(iou_fn(params).mean())]}
    print(f"[{name}] start: IoU {history['iou'][0]:.4f}", flush=True)
    t0 = time.perf_counter()
    base = jax.random.key(seed)
    for s in range(1, steps + 1):
        params, state, value, gnorm = step(params, state, jax.random.fold_in(base, s))
        history["loss"].append(float(value))
        if s % every == 0 or s == steps:
            iou = iou_fn(params)
            history["iou_step"].append(s)
            history["iou"].append(float(iou.mean()))
            print(f"[{name}] step {s:4d}  loss {float(value):.3e}  |grad| {float(gnorm):.2e}  "
                  f"IoU {float(iou.mean()):.4f} (views {' '.join(f'{x:.3f}' for x in np.asarray(iou))})  "
                  f"({time.perf_counter() - t0:.1f} s)", flush=True)
    history["seconds"] = time.perf_counter() - t0
    return params, history


# --- pictures (PIL only: matplotlib is not a dependency) -------------------------------

COLORS = {"pose, edge samples": (31, 119, 180), "pose, edge_samples=0": (214, 39, 40),
          "shape": (44, 160, 44)}


def _panel(draw, box, series, title, log=False, ylim=None):
    x0, y0, x1, y1 = box
    draw.rectangle(box, outline=(0, 0, 0))
    draw.text((x0 + 4, y0 - 14), title, fill=(0, 0, 0))
    values = [v for xs, ys, _ in series for v in ys if np.isfinite(v) and (v > 0 or not log)]
    if not values:
        return
    f = np.log10 if log else (lambda y: y)
    lo, hi = ylim if ylim else (f(min(values)), f(max(values)))
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    xmax = max(max(xs) for xs, _, _ in series if len(xs)) or 1
    for frac in (0.0, 0.5, 1.0):
        y = y1 - frac * (y1 - y0)
        label = lo + frac * (hi - lo)
        draw.text((x0 - 44, y - 6), f"{10 ** label:.1e}" if log else f"{label:.2f}", fill=(0, 0, 0))
    draw.text((x1 - 30, y1 + 4), f"{xmax}", fill=(0, 0, 0))
    draw.text((x0, y1 + 4), "0", fill=(0, 0, 0))
    draw.text((0.5 * (x0 + x1) - 12, y1 + 4), "step", fill=(0, 0, 0))
    for xs, ys, color in series:
        pts = [(x0 + (x1 - x0) * x / xmax, y1 - (y1 - y0) * (f(y) - lo) / (hi - lo))
               for x, y in zip(xs, ys) if np.isfinite(y) and (y > 0 or not log)]
        if len(pts) > 1:
            draw.line(pts, fill=color, width=2)
        elif pts:
            draw.ellipse([pts[0][0] - 2, pts[0][1] - 2, pts[0][0] + 2, pts[0][1] + 2], fill=color)


def plot_curves(path: str, histories: dict) -> None:
    img = Image.new("RGB", (900, 380), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    loss = [(list(range(1, len(h["loss"]) + 1)), h["loss"], COLORS[n]) for n, h in histories.items()]
    iou = [(h["iou_step"], h["iou"], COLORS[n]) for n, h in histories.items()]
    _panel(draw, (60, 30, 430, 320), loss, "loss per step (log scale)", log=True)
    _panel(draw, (510, 30, 880, 320), iou, "mask IoU (mean over views)", ylim=(0.0, 1.0))
    for k, name in enumerate(histories):
        draw.line([(70 + 280 * k, 355), (100 + 280 * k, 355)], fill=COLORS[name], width=3)
        draw.text((106 + 280 * k, 349), name, fill=(0, 0, 0))
    img.save(path)


def save_views(path: str, columns: dict, scale: int) -> None:
    """One row per view, one column per ``(name, (views, H, W) masks)``."""
    names = list(columns)
    views, h, w = np.asarray(columns[names[0]]).shape
    cell_w, cell_h, pad, top = w * scale, h * scale, 4, 16
    img = Image.new("RGB", (len(names) * (cell_w + pad) + pad, top + views * (cell_h + pad) + pad),
                    (128, 128, 128))
    draw = ImageDraw.Draw(img)
    for c, name in enumerate(names):
        x = pad + c * (cell_w + pad)
        draw.text((x, 2), name, fill=(255, 255, 255))
        masks = np.asarray(columns[name])
        for r in range(views):
            tile = Image.fromarray(np.uint8(np.clip(masks[r], 0, 1) * 255 + 0.5))
            img.paste(tile.resize((cell_w, cell_h), Image.NEAREST), (x, top + pad + r * (cell_h + pad)))
    img.save(path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=64, help="image width = height")
    parser.add_argument("--views", type=int, default=4, help="cameras around the object")
    parser.add_argument("--steps", type=int, default=100, help="Adam steps of each pose fit")
    parser.add_argument("--shape-steps", type=int, default=100, help="Adam steps of the shape fit")
    parser.add_argument("--lr", type=float, default=0.03, help="Adam step size of the pose fits (cosine decay)")
    parser.add_argument("--shape-lr", type=float, default=0.01, help="Adam step size of the vertex offsets")
    parser.add_argument("--smooth", type=float, default=10.0, help="weight of the Laplacian term")
    parser.add_argument("--every", type=int, default=10, help="report the IoU every this many steps")
    parser.add_argument("--out", default=OUTPUT, help="folder for the PNGs and summary.json (default: %(default)s)")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    t_start = time.perf_counter()

    v_spot, f_spot = spot_vertices_faces()
    cams = make_cameras(args.views, args.size)
    edge_samples = args.size * args.size  # per view: one per pixel
    target_key = jax.random.key(TARGET_KEY)

    # --- 1. pose from masks --------------------------------------------------------------
    spot = mask_scene(v_spot, f_spot)
    v0 = jnp.asarray(v_spot)
    # Masks with the target's key, for the target, the IoU and the pictures (one
    # compilation per mesh: the scene is an argument).
    masks = jax.jit(lambda scene, v: render_alphas(scene, cams, v, target_key, 0))
    target = masks(spot, v0)

    def pose_iou(pose):
        return soft_iou(masks(spot, posed(v0, pose)), target)

    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    start = {"translation": jnp.asarray([0.22, -0.12, 0.15], jnp.float32),
             "rotation": jnp.asarray(np.radians(50.0) * axis, jnp.float32),
             "log_scale": jnp.asarray(np.log(0.7), jnp.float32)}
    start_iou = float(pose_iou(start).mean())
    print(f"target: Spot ({len(v_spot)} vertices), {args.views} views of {args.size} x {args.size}, "
          f"spp={SPP}; start pose IoU {start_iou:.4f}", flush=True)

    def pose_loss(es):
        return lambda pose, key: jnp.mean(
            (render_alphas(spot, cams, posed(v0, pose), key, es) - target) ** 2)

    histories, results = {}, {}
    fitted = {}
    for name, es in (("pose, edge samples", edge_samples), ("pose, edge_samples=0", 0)):
        pose, hist = fit(pose_loss(es), pose_iou, start, steps=args.steps, lr=args.lr,
                         every=args.every, name=name, seed=1)
        histories[name], fitted[name] = hist, pose
        results[name] = dict(edge_samples=es, steps=args.steps, start_iou=hist["iou"][0],
                             final_iou=hist["iou"][-1], seconds=round(hist["seconds"], 2),
                             pose={k: np.asarray(v).round(4).tolist() for k, v in pose.items()})
        reached = [s for s, i in zip(hist["iou_step"], hist["iou"]) if i >= 0.98]
        results[name]["first_step_iou_0.98"] = reached[0] if reached else None
        print(f"[{name}] IoU {hist['iou'][0]:.4f} -> {hist['iou'][-1]:.4f} in {args.steps} steps, "
              f"{hist['seconds']:.1f} s (IoU >= 0.98 first seen at step "
              f"{reached[0] if reached else 'never'})", flush=True)

    # --- 2. shape from masks -------------------------------------------------------------
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    v_sphere = jnp.asarray(sphere.vertices, jnp.float32)
    f_sphere = np.asarray(sphere.faces)
    ball = mask_scene(np.asarray(v_sphere), f_sphere)
    laplacian = uniform_laplacian(f_sphere, len(v_sphere))

    def shape_iou(offsets):
        return soft_iou(masks(ball, v_sphere + offsets), target)

    def shape_loss(offsets, key):
        v = v_sphere + offsets
        silhouette = jnp.mean((render_alphas(ball, cams, v, key, edge_samples) - target) ** 2)
        return silhouette + args.smooth * jnp.mean(jnp.sum(laplacian(v) ** 2, axis=-1))

    name = "shape"
    offsets, hist = fit(shape_loss, shape_iou, jnp.zeros_like(v_sphere), steps=args.shape_steps,
                        lr=args.shape_lr, every=args.every, name=name, seed=2)
    histories[name] = hist
    results[name] = dict(edge_samples=edge_samples, steps=args.shape_steps, start_iou=hist["iou"][0],
                         final_iou=hist["iou"][-1], seconds=round(hist["seconds"], 2))
    print(f"[shape] IoU {hist['iou'][0]:.4f} -> {hist['iou'][-1]:.4f} in {args.shape_steps} steps, "
          f"{hist['seconds']:.1f} s", flush=True)
    trimesh.Trimesh(np.asarray(v_sphere + offsets), f_sphere, process=False).export(
        os.path.join(args.out, "shape.ply"))

    # --- 3. pictures and summary ---------------------------------------------------------
    columns = {"target": target,
               "pose start": masks(spot, posed(v0, start)),
               "pose fit": masks(spot, posed(v0, fitted["pose, edge samples"])),
               "edge_samples=0": masks(spot, posed(v0, fitted["pose, edge_samples=0"])),
               "sphere": masks(ball, v_sphere),
               "shape fit": masks(ball, v_sphere + offsets)}
    save_views(os.path.join(args.out, "views.png"), columns, scale=max(1, 128 // args.size))
    plot_curves(os.path.join(args.out, "loss.png"), histories)
    summary = dict(size=args.size, views=args.views, spp=SPP, edge_samples_per_view=edge_samples,
                   runs=results, histories=histories, total_seconds=round(time.perf_counter() - t_start, 2))
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print(f"pose IoU {results['pose, edge samples']['start_iou']:.4f} -> "
          f"{results['pose, edge samples']['final_iou']:.4f} with edge samples, -> "
          f"{results['pose, edge_samples=0']['final_iou']:.4f} with edge_samples=0; shape IoU "
          f"{results['shape']['start_iou']:.4f} -> {results['shape']['final_iou']:.4f}; "
          f"{summary['total_seconds']:.0f} s in all; files in {os.path.abspath(args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
