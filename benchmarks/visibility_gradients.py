"""Boundary gradients of jc.render: accuracy against central differences and Mitsuba 3,
what they cost against the primal render, and the error/time price list.

    python benchmarks/visibility_gradients.py                  # every part
    python benchmarks/visibility_gradients.py --part silhouette --keys 4

Parts:
  silhouette  a pure-silhouette problem (the mesh shows albedo 1 on black, 128 x 128,
              loss ``sum(w * alpha)`` with ``w`` a horizontal ramp) on a closed scan
              (the rocker arm) and a CAD mesh (fandisk): d loss / d theta for a
              translation, a rotation, a scale and a camera-eye motion, jaxcast
              (``spp=16``, ``edge_samples = H * W``, mean over ``--keys`` keys) against
              central differences of 2048-spp renders and Mitsuba 3's
              ``direct_projective`` (``benchmarks/mitsuba_reference.py``, if installed).
  shaded      the rocker arm on a ground plane, Lambert, one point light with shadows:
              d sum(w * image) / d (light x, light y, mesh x); the mesh motion at
              ``--vertex-spp`` samples per pixel over ``--vertex-keys`` keys, with the
              interior term alone (``edge_samples=0``) over the same keys.
  sweep       error and time of the shaded light-x derivative against ``edge_samples``
              and ``spp``.
  cost        the Stanford bunny (69,451 faces) at 256 x 256, ``spp=16``: the gradient
              with ``edge_samples = H * W`` against the primal render; Mitsuba's primal
              and gradient on the same scene.

Writes ``benchmarks/results/visibility_gradients.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import BUNNY, RESULTS, machine, moved  # noqa: E402

import jaxcast as jc  # noqa: E402
from jaxcast.testing import DATA_DIR  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
MESHES = {"rocker-arm": os.path.join(DATA_DIR, "rocker-arm.obj.gz"),
          "fandisk": os.path.join(DATA_DIR, "fandisk.obj.gz")}
EYE, TARGET, UP, FOV = (0.3, 0.5, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 40.0
MOTIONS = {
    "translate": ("translate", (1.0, 0.0, 0.0)),
    "rotate": ("rotate", (0.0, 1.0, 0.0), (0.0, 0.0, 0.0)),
    "scale": ("scale", (0.0, 0.0, 0.0)),
    "eye": ("eye", (1.0, 0.0, 0.0)),
}
# Central differences step: small, because the loss is not smooth everywhere (rotating
# the rocker arm by 0.005 rad turns one of its flat faces edge-on, and the slope of
# the coverage changes there by a factor of 4): a step of 1e-2 straddles that kink.
FD_STEP = 3e-3
FD_SPP = 2048


def unit_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices centred on the bounding box, bounding sphere of radius 1; faces."""
    mesh = jc.load(path)
    v = np.asarray(mesh.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    v = (v - (lo + hi) / 2)
    v = v / np.linalg.norm(v, axis=1).max()
    return v.astype(np.float32), np.asarray(mesh.faces)


def ramp(width: int, height: int) -> np.ndarray:
    return np.broadcast_to(np.linspace(0, 1, width), (height, width)).astype(np.float32)


def camera(motion: tuple, theta, width: int, height: int) -> jc.Camera:
    eye = jnp.asarray(EYE, jnp.float32)
    if motion[0] == "eye":
        eye = eye + theta * jnp.asarray(motion[1], jnp.float32)
    return jc.Camera.look_at(eye, jnp.asarray(TARGET), up=UP, fov_deg=FOV, width=width, height=height)


def timed(fn, *args, repeats: int = 3):
    """``(result, median seconds)`` of warm calls (one call first to compile)."""
    jax.block_until_ready(fn(*args))
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return out, float(np.median(times))


def keys(n: int, start: int = 0) -> list:
    return [jax.random.key(start + i) for i in range(n)]


def estimate(grad_fn, theta, n_keys: int):
    """Mean, standard error and per-key values of a stochastic gradient, and its time."""
    _, seconds = timed(grad_fn, theta, jax.random.key(10_000))
    values = np.array([float(grad_fn(theta, k)) for k in keys(n_keys)])
    return dict(mean=float(values.mean()), se=float(values.std(ddof=1) / np.sqrt(values.size)),
                values=values.tolist(), seconds=seconds)


def central_difference(value_fn, theta: float, h: float = FD_STEP) -> float:
    key = jax.random.key(20_000)  # the same samples on both sides
    return (float(value_fn(theta + h, key)) - float(value_fn(theta - h, key))) / (2 * h)


def mitsuba():
    try:
        import mitsuba_reference
    except ImportError as e:
        print(f"Mitsuba not measured: {e}")
        return None
    return mitsuba_reference


def part_silhouette(args, record) -> None:
    size = 128
    w = ramp(size, size)
    mi = mitsuba()
    rows = []
    for name, path in MESHES.items():
        v0, faces = unit_mesh(path)
        scene = jc.Scene([jc.Mesh(v0, faces)], materials=[jc.Material((1, 1, 1))],
                         background=(0, 0, 0))
        for mname, motion in MOTIONS.items():
            def loss(theta, key, spp, edge_samples):
                v = moved(jnp.asarray(v0), motion, theta, jnp)
                out = jc.render(scene.refit(v), camera(motion, theta, size, size), spp=spp,
                                key=key, edge_samples=edge_samples)
                return jnp.sum(jnp.asarray(w) * out.alpha)

            grad = jax.jit(jax.grad(lambda t, k: loss(t, k, 16, size * size)))
            est = estimate(grad, 0.0, args.keys)
            value = jax.jit(lambda t, k: loss(t, k, FD_SPP, 0))
            t0 = time.perf_counter()
            fd = central_difference(value, 0.0)
            fd_s = time.perf_counter() - t0
            row = dict(mesh=name, faces=int(faces.shape[0]), motion=mname, jaxcast=est["mean"],
                       se=est["se"], grad_s=est["seconds"], fd=fd, fd_s=fd_s,
                       error_vs_fd=(est["mean"] - fd) / abs(fd))
            if mi is not None:
                m = mi.silhouette_gradient(v0.astype(np.float64), faces, eye=EYE, target=TARGET,
                                           up=UP, fov_deg=FOV, width=size, height=size, weights=w,
                                           motion=motion, spp=args.mitsuba_spp)
                row.update(mitsuba=float(m["gradient"]), mitsuba_s=float(m["gradient_seconds"]),
                           error_vs_mitsuba=(est["mean"] - m["gradient"]) / abs(m["gradient"]))
            rows.append(row)
            print(json.dumps(row), flush=True)
    record["silhouette"] = rows


LIGHT = (1.5, 3.0, 1.0)
SHADED_PARAMS = {"light x": 0, "light y": 1, "mesh x": 2}


def shaded_setup(size: int):
    """The rocker arm (smooth normals) on a ground slab under one shadowing point light,
    and ``loss(theta, which, key, spp, edge_samples)``: ``sum(w * image)`` with the
    light moved along x (``which = 0``) or y (1), or the mesh along x (2), by ``theta``."""
    import trimesh

    v0, faces = unit_mesh(MESHES["rocker-arm"])
    ground = trimesh.creation.box((6.0, 0.1, 6.0))
    ground.apply_translation((0, float(v0[:, 1].min()) - 0.05, 0))
    mesh = jc.Mesh.from_trimesh(trimesh.Trimesh(v0, faces, process=False), vertex_normals=True)
    scene = jc.Scene([mesh, ground], materials=[jc.Material((0.9, 0.6, 0.3)), jc.Material((0.7, 0.7, 0.7))],
                     lights=[jc.PointLight(LIGHT, 12.0, shadows=True)], ambient=0.05,
                     background=(0, 0, 0))
    ground_v = jnp.asarray(ground.vertices, jnp.float32)
    w = jnp.asarray(ramp(size, size))[..., None]
    cam = jc.Camera.look_at(jnp.asarray((0.5, 2.0, 3.5)), jnp.asarray((0.0, -0.3, 0.0)), fov_deg=45.0,
                            width=size, height=size)

    def loss(theta, which, key, spp, edge_samples):
        position = jnp.asarray(LIGHT)
        lit = scene
        if which < 2:
            position = position + theta * jnp.eye(3)[which]
        else:
            lit = lit.refit([jnp.asarray(v0) + theta * jnp.asarray([1.0, 0, 0]), ground_v])
        lit = lit.replace(lights=[jc.PointLight(position, 12.0, shadows=True)])
        out = jc.render(lit, cam, spp=spp, key=key, edge_samples=edge_samples)
        return jnp.sum(w * out.image)

    return loss


def part_shaded(args, record) -> None:
    size = 128
    loss = shaded_setup(size)
    # Central differences render without edge samples: a saved run's still hold.
    previous_fd = ({r["parameter"]: r["fd"] for r in record.get("shaded", []) if "fd" in r}
                   if args.reuse_fd else {})
    rows = []
    for pname, which in SHADED_PARAMS.items():
        # Moving the mesh moves hit points fast where it is seen edge-on: the interior
        # term's samples on its contour spread widely, and more samples per pixel (a
        # finer stratified grid) narrow that spread faster than more keys do.
        spp, n_keys = (args.vertex_spp, args.vertex_keys) if which == 2 else (16, args.keys)
        grad = jax.jit(jax.grad(lambda t, k: loss(t, which, k, spp, size * size)))
        est = estimate(grad, 0.0, n_keys)
        interior_grad = jax.jit(jax.grad(lambda t, k: loss(t, which, k, spp, 0)))
        interior = np.array([float(interior_grad(0.0, k))
                             for k in keys(n_keys if which == 2 else 1)])
        fd = previous_fd.get(pname)
        if fd is None:
            fd = central_difference(jax.jit(lambda t, k: loss(t, which, k, FD_SPP, 0)), 0.0)
        row = dict(parameter=pname, spp=spp, keys=len(est["values"]),
                   std=float(np.std(est["values"], ddof=1)), jaxcast=est["mean"], se=est["se"],
                   interior_only=float(interior.mean()),
                   interior_se=(float(interior.std(ddof=1) / np.sqrt(interior.size))
                                if interior.size > 1 else None),
                   fd=fd, error_vs_fd=(est["mean"] - fd) / abs(fd), grad_s=est["seconds"])
        rows.append(row)
        print(json.dumps(row), flush=True)
    record["shaded"] = rows


def part_sweep(args, record) -> None:
    size = 128
    loss = shaded_setup(size)
    reference = next((r["fd"] for r in record.get("shaded", []) if r["parameter"] == "light x"), None)
    if reference is None:
        reference = central_difference(jax.jit(lambda t, k: loss(t, 0, k, FD_SPP, 0)), 0.0)
    primal = jax.jit(lambda t, k, spp: loss(t, 0, k, spp, 0), static_argnums=2)
    rows = []
    for spp in (1, 4, 16):
        _, primal_s = timed(primal, 0.0, jax.random.key(0), spp)
        for n in (0, 1024, 4096, 16384, 65536):
            grad = jax.jit(jax.grad(lambda t, k: loss(t, 0, k, spp, n)))
            est = estimate(grad, 0.0, args.keys)
            values = np.asarray(est["values"])
            rms = float(np.sqrt(np.mean((values - reference) ** 2)) / abs(reference))
            row = dict(spp=spp, edge_samples=n, rms_error=rms, bias=(est["mean"] - reference) / abs(reference),
                       grad_s=est["seconds"], primal_s=primal_s)
            rows.append(row)
            print(json.dumps(row), flush=True)
    record["sweep"] = dict(reference=reference, rows=rows)


def part_cost(args, record) -> None:
    size, spp = 256, 16
    v0, faces = unit_mesh(BUNNY)
    scene = jc.Scene([jc.Mesh(v0, faces)], materials=[jc.Material((1, 1, 1))], background=(0, 0, 0))
    w = jnp.asarray(ramp(size, size))
    motion = MOTIONS["translate"]

    def loss(theta, key, edge_samples):
        v = moved(jnp.asarray(v0), motion, theta, jnp)
        out = jc.render(scene.refit(v), camera(motion, 0.0, size, size), spp=spp, key=key,
                        edge_samples=edge_samples)
        return jnp.sum(w * out.alpha)

    key = jax.random.key(0)
    _, primal_s = timed(jax.jit(lambda t, k: loss(t, k, 0)), 0.0, key)
    _, interior_s = timed(jax.jit(jax.value_and_grad(lambda t, k: loss(t, k, 0))), 0.0, key)
    _, edge_s = timed(jax.jit(jax.value_and_grad(lambda t, k: loss(t, k, size * size))), 0.0, key)
    row = dict(faces=int(faces.shape[0]), size=size, spp=spp, primal_s=primal_s,
               grad_interior_s=interior_s, grad_edges_s=edge_s, ratio=edge_s / primal_s)
    mi = mitsuba()
    if mi is not None:
        m = mi.silhouette_gradient(v0.astype(np.float64), faces, eye=EYE, target=TARGET, up=UP,
                                   fov_deg=FOV, width=size, height=size, weights=np.asarray(w),
                                   motion=motion, spp=spp)
        row.update(mitsuba_primal_s=float(m["primal_seconds"]), mitsuba_grad_s=float(m["gradient_seconds"]))
    print(json.dumps(row), flush=True)
    record["cost"] = row


PARTS = {"silhouette": part_silhouette, "shaded": part_shaded, "sweep": part_sweep, "cost": part_cost}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=sorted(PARTS), action="append",
                        help="run only these parts (repeatable; default: all)")
    parser.add_argument("--keys", type=int, default=8, help="keys per stochastic estimate")
    parser.add_argument("--vertex-keys", type=int, default=16,
                        help="keys for the shaded scene's mesh-motion derivative")
    parser.add_argument("--vertex-spp", type=int, default=256,
                        help="samples per pixel for the shaded scene's mesh-motion derivative")
    parser.add_argument("--reuse-fd", action="store_true",
                        help="shaded part: take the central differences from --out's saved run")
    parser.add_argument("--mitsuba-spp", type=int, default=256)
    parser.add_argument("--out", default=os.path.join(RESULTS, "visibility_gradients.json"))
    args = parser.parse_args(argv)
    record = {"machine": machine(), "date": time.strftime("%Y-%m-%d")}
    if os.path.exists(args.out):
        with open(args.out) as f:
            record = {**json.load(f), **record}
    for name in args.part or list(PARTS):
        PARTS[name](args, record)
        with open(args.out, "w") as f:
            json.dump(record, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
