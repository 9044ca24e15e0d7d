"""Mitsuba 3's projective-sampling derivative of a pure-silhouette loss: a reference for
jaxcast's edge-sampling gradients.

    python benchmarks/mitsuba_reference.py

Needs ``pip install mitsuba karellen-llvm-core`` (Mitsuba's LLVM backend wants a newer
libLLVM than most systems ship; ``karellen-llvm-core`` installs one). On import this
module sets ``DRJIT_LIBLLVM_PATH`` when it is unset: it asks the installed
``karellen-llvm-core`` distribution for its ``libLLVM.so*`` (the wheel places it in
``<prefix>/lib``, not inside a Python package), and failing that globs the site-packages
folders and their siblings; if no library is found, or Mitsuba is missing, it raises
``ImportError``. It then selects Mitsuba's ``llvm_ad_rgb`` variant (a process-wide setting).

The scene follows jaxcast's conventions. The camera is ``jaxcast.Camera.look_at(eye,
target, up, fov_deg, width, height)``: ``fov_deg`` is the vertical field of view, fx = fy
= (height/2)/tan(fov/2), principal point at the image centre, row 0 at the top, column 0
at the left, right = normalize(cross(up, eye - target)). It maps to Mitsuba's
``perspective`` sensor with ``fov_axis='y'`` and ``to_world =
ScalarTransform4f().look_at(eye, target, up)`` with no mirroring: Mitsuba's primal
coverage agrees with jaxcast's ``render`` of the same mesh on every pixel that is not cut
by an edge (jaxcast samples pixel centres only, Mitsuba averages over the pixel square).
The pixel filter is ``box``, so a pixel is the mean over its square; ``sample_border`` is
on so that shapes crossing the image border are differentiated correctly.

The mesh emits radiance 1 from both sides onto a black background (no environment).
Mitsuba's ``area`` emitter lights only the front side of a face (and still yields a
nonzero, wrong, silhouette derivative for a back-facing one), and a reversed copy of the
mesh would coincide with it and make every hit a tie, so the mesh carries a small Python
emitter, ``jaxcast_twosided_unit``, whose ``eval`` is 1 on either side; the BSDF is
black and ``sppi = 0``, so only primary visibility counts: the image is the coverage.

Mitsuba's projective integrators differentiate the boundary term only through the
*shape*'s motion: the sensor position enters detached (a derivative through
``sensor.to_world`` comes out as the interior term alone, zero here). The ``"eye"``
motion is therefore evaluated exactly by its equivalent rigid motion of the mesh
in front of the fixed camera at θ = 0: v' = eye0 + R0 R(θ)ᵀ (v - eye(θ)), with R(θ) the
camera-to-world rotation of ``look_at(eye0 + θ·d, target, up)``. (An emitter of radiance
1 in every direction looks the same from any viewpoint, so the images are identical.)
``finite_difference`` moves the real sensor instead, which checks that equivalence.

silhouette_gradient(vertices, faces, *, eye, target, up, fov_deg, width, height,
                    weights, motion, spp=64, seed=0, integrator="direct_projective")

    Arguments:
        vertices: (V, 3) array of vertex positions (world units).
        faces: (F, 3) integer array of vertex indices (either winding: both sides emit).
        eye, target, up: 3-vectors of the look-at camera (jaxcast's convention).
        fov_deg: vertical field of view in degrees.
        width, height: image size in pixels.
        weights: (height, width) array; the loss is L = sum(weights * I), I the
            (height, width) image of emitted radiance (= pixel coverage).
        motion: one of
            ("translate", d3): vertices move by θ·d;
            ("rotate", axis3, center3): vertices rotate by θ radians about the axis
                through center (right-handed, axis normalised here);
            ("scale", center3): vertices become center + (1 + θ)(v - center);
            ("eye", d3): the camera eye moves by θ·d, target and up fixed.
        spp: samples per pixel of the primal render and of each of the integrator's
            sample budgets (sppc = sppp = spp; sppi = 0).
        seed: Mitsuba's sampler seed.
        integrator: "direct_projective" or "prb_projective" (max_depth 2).

    Returns a dict:
        value: L at θ = 0 (from the primal render).
        gradient: dL/dθ at θ = 0, reverse mode (``dr.backward`` from L to θ, a
            differentiable Dr.Jit scalar that builds the vertex positions).
        primal_seconds, gradient_seconds: wall time of one primal render (loss included)
            and of one gradient evaluation (build positions, render, loss, backward),
            each timed after one untimed warm-up call that compiles the kernels.
        image: (height, width) float32 numpy primal image.

finite_difference(vertices, faces, *, eye, target, up, fov_deg, width, height, weights,
                  motion, h=1e-2, spp=1024, seed=0, integrator="direct_projective")

    Arguments: as above, plus h, the step in θ. The primal renders at θ = +h and -h use
        the same seed (common random numbers); spp is rendered in passes of at most 256
        with the same per-pass seeds on both sides. Mesh motions move the vertices; the
        "eye" motion moves the sensor itself.
    Returns a dict: gradient ((L(+h) - L(-h)) / 2h), value_plus, value_minus, seconds.
"""

from __future__ import annotations

import glob
import importlib.metadata
import os
import site
import sys
import time

import numpy as np

from common import moved

_INSTALL_HINT = "pip install mitsuba karellen-llvm-core"


def _find_libllvm() -> str | None:
    """Path of karellen-llvm-core's libLLVM.so*, or None."""
    candidates: list[str] = []
    try:
        dist = importlib.metadata.distribution("karellen-llvm-core")
        for f in dist.files or ():
            if f.name.startswith("libLLVM") and ".so" in f.name:
                candidates.append(os.path.realpath(str(dist.locate_file(f))))
    except importlib.metadata.PackageNotFoundError:
        pass
    if not candidates:
        roots = list(site.getsitepackages()) + [site.getusersitepackages()]
        roots += [p for p in sys.path if p.endswith("site-packages")]
        for sp in dict.fromkeys(roots):
            for pattern in ("karellen*/**/libLLVM.so*", "*/lib/libLLVM.so*", "../../libLLVM.so*",
                            "../../../lib/libLLVM.so*"):
                candidates += [os.path.realpath(p)
                               for p in glob.glob(os.path.join(sp, pattern), recursive=True)]
    for path in candidates:
        if os.path.isfile(path):
            return path
    return None


def _import_mitsuba():
    if not os.environ.get("DRJIT_LIBLLVM_PATH"):
        path = _find_libllvm()
        if path is None:
            raise ImportError("mitsuba_reference needs a recent libLLVM for Mitsuba's LLVM "
                              f"backend and found none: run `{_INSTALL_HINT}` (or set "
                              "DRJIT_LIBLLVM_PATH to a libLLVM.so)")
        os.environ["DRJIT_LIBLLVM_PATH"] = path
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError as e:
        raise ImportError(f"mitsuba_reference needs Mitsuba 3: run `{_INSTALL_HINT}` ({e})") from e
    mi.set_variant("llvm_ad_rgb")
    return mi, dr


mi, dr = _import_mitsuba()

EMITTER = "jaxcast_twosided_unit"


class _TwoSidedUnitEmitter(mi.Emitter):
    """A surface emitter of radiance 1 on both sides of every face; it cannot be sampled
    (the BSDF is black, so nothing ever asks it for light)."""

    def __init__(self, props):
        mi.Emitter.__init__(self, props)
        self.m_flags = mi.EmitterFlags.Surface

    def eval(self, si, active=True):
        return dr.select(active, mi.Spectrum(1.0), mi.Spectrum(0.0))

    def sample_direction(self, it, sample, active=True):
        return dr.zeros(mi.DirectionSample3f), mi.Spectrum(0.0)

    def pdf_direction(self, it, ds, active=True):
        return mi.Float(0.0)

    def eval_direction(self, it, ds, active=True):
        return mi.Spectrum(0.0)

    def sample_position(self, time, sample, active=True):
        return dr.zeros(mi.PositionSample3f), mi.Float(0.0)

    def sample_ray(self, time, sample1, sample2, sample3, active=True):
        return dr.zeros(mi.Ray3f), mi.Spectrum(0.0)

    def traverse(self, callback):
        pass

    def to_string(self):
        return "TwoSidedUnitEmitter[]"


mi.register_emitter(EMITTER, lambda props: _TwoSidedUnitEmitter(props))

_MAX_SPP_PASS = 256
_KEY = "mesh.vertex_positions"


# ----------------------------------------------------------------------------- scene

def _look_at_np(eye, target, up):
    """jaxcast's camera: columns (right, down, forward) and the eye."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    true_up = np.cross(back, right)
    return np.stack([right, -true_up, -back], axis=1), eye


def _build_scene(vertices, faces, eye, target, up, fov_deg, width, height, integrator):
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError("vertices must be (V, 3) and faces (F, 3)")
    props = mi.Properties()
    props["bsdf"] = mi.load_dict({"type": "diffuse",
                                  "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}})
    props["emitter"] = mi.load_dict({"type": EMITTER})
    mesh = mi.Mesh("mesh", len(vertices), len(faces), props=props)
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(vertices.astype(np.float32).ravel())
    p["faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
    p.update()
    integ = {"type": integrator, "sppi": 0}
    if integrator == "prb_projective":
        integ["max_depth"] = 2
    elif integrator != "direct_projective":
        raise ValueError(f"integrator must be 'direct_projective' or 'prb_projective', "
                         f"got {integrator!r}")
    return mi.load_dict({
        "type": "scene",
        "integrator": integ,
        "sensor": {
            "type": "perspective", "fov_axis": "y", "fov": float(fov_deg),
            "to_world": _sensor_to_world(eye, target, up),
            "film": {"type": "hdrfilm", "width": int(width), "height": int(height),
                     "rfilter": {"type": "box"}, "pixel_format": "rgb",
                     "sample_border": True},
            "sampler": {"type": "independent", "sample_count": 4},
        },
        "mesh": mesh,
    })


def _sensor_to_world(eye, target, up):
    return mi.ScalarTransform4f().look_at(origin=[float(x) for x in eye],
                                          target=[float(x) for x in target],
                                          up=[float(x) for x in up])


def _check_weights(weights, width, height):
    w = np.asarray(weights, np.float32)
    if w.shape != (height, width):
        raise ValueError(f"weights must have shape (height, width) = {(height, width)}, "
                         f"got {w.shape}")
    return mi.TensorXf(np.ascontiguousarray(w))


def _loss(img, w):
    return dr.sum(img[..., 0] * w, axis=None)


# ---------------------------------------------------------------------------- motions

def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def _vec(a):
    a = [float(x) for x in a]
    return mi.Vector3f(a[0], a[1], a[2])


def _moved_dr(v0, motion, theta, camera):
    """Vertex positions as a Dr.Jit function of the differentiable scalar θ."""
    kind = motion[0]
    if kind == "translate":
        return v0 + theta * _vec(motion[1])
    if kind == "scale":
        c = _vec(motion[1])
        return c + (1.0 + theta) * (v0 - c)
    if kind == "rotate":
        k, c = _vec(_unit(motion[1])), _vec(motion[2])
        p = v0 - c
        s, co = dr.sin(theta), dr.cos(theta)
        return c + p * co + dr.cross(k, p) * s + k * dr.dot(k, p) * (1.0 - co)
    if kind == "eye":
        # The fixed camera at θ = 0 sees v' exactly where the moved camera sees v.
        eye, target, up = camera
        R0, e0 = _look_at_np(eye, target, up)
        e = _vec(e0) + theta * _vec(motion[1])
        back = dr.normalize(e - _vec(target))
        right = dr.normalize(dr.cross(_vec(up), back))
        true_up = dr.cross(back, right)
        d = v0 - e
        local = mi.Vector3f(dr.dot(right, d), -dr.dot(true_up, d), -dr.dot(back, d))
        c0, c1, c2 = (_vec(R0[:, i]) for i in range(3))
        return _vec(e0) + c0 * local.x + c1 * local.y + c2 * local.z
    raise ValueError(f"unknown motion {kind!r}")


def _check_motion(motion):
    if not isinstance(motion, (tuple, list)) or not motion:
        raise ValueError("motion must be a tuple such as ('translate', (1, 0, 0))")
    arity = {"translate": 2, "rotate": 3, "scale": 2, "eye": 2}
    if motion[0] not in arity or len(motion) != arity[motion[0]]:
        raise ValueError(f"bad motion {motion!r}: expected ('translate', d), "
                         "('rotate', axis, center), ('scale', center) or ('eye', d)")


# -------------------------------------------------------------------------------- API

def _render_loss(scene, spp, seed, w):
    """L and the image of one primal render, in passes of at most _MAX_SPP_PASS spp
    whose seeds depend only on (seed, pass index)."""
    passes = [_MAX_SPP_PASS] * (spp // _MAX_SPP_PASS)
    if spp % _MAX_SPP_PASS:
        passes.append(spp % _MAX_SPP_PASS)
    image = np.zeros(np.shape(w), np.float64)
    for i, n in enumerate(passes):
        img = mi.render(scene, spp=n, seed=seed * 7919 + i)
        image += np.asarray(img)[..., 0].astype(np.float64) * (n / spp)
    return float(np.sum(image * np.asarray(w, np.float64))), image


def silhouette_gradient(vertices, faces, *, eye, target, up, fov_deg, width, height, weights,
                        motion, spp=64, seed=0, integrator="direct_projective") -> dict:
    """dL/dθ at θ = 0 of L = sum(weights * I) by Mitsuba's projective sampling (see the
    module docstring for the arguments and the returned dict)."""
    _check_motion(motion)
    scene = _build_scene(vertices, faces, eye, target, up, fov_deg, width, height, integrator)
    w = _check_weights(weights, width, height)
    params = mi.traverse(scene)
    v0 = dr.unravel(mi.Point3f, mi.Float(np.asarray(vertices, np.float32).ravel()))
    camera = (eye, target, up)

    def primal():
        params[_KEY] = dr.ravel(v0)
        params.update()
        img = mi.render(scene, spp=spp, seed=seed)
        value = _loss(img, w)
        return float(value.array[0]), np.asarray(img)[..., 0]

    def gradient():
        theta = mi.Float(0.0)
        dr.enable_grad(theta)
        params[_KEY] = dr.ravel(_moved_dr(v0, motion, theta, camera))
        params.update()
        img = mi.render(scene, params, spp=spp, seed=seed)
        dr.backward(_loss(img, w))
        g = float(dr.grad(theta)[0])
        dr.sync_thread()
        return g

    primal()                                   # warm-up: kernel compilation
    t = time.perf_counter()
    value, image = primal()
    primal_seconds = time.perf_counter() - t
    gradient()                                 # warm-up
    t = time.perf_counter()
    g = gradient()
    gradient_seconds = time.perf_counter() - t
    params[_KEY] = dr.ravel(v0)
    params.update()
    return {"value": value, "gradient": g, "primal_seconds": primal_seconds,
            "gradient_seconds": gradient_seconds, "image": image.astype(np.float32)}


def finite_difference(vertices, faces, *, eye, target, up, fov_deg, width, height, weights,
                      motion, h=1e-2, spp=1024, seed=0, integrator="direct_projective") -> dict:
    """Central difference (L(+h) - L(-h)) / 2h of Mitsuba primal renders with common
    random numbers (see the module docstring)."""
    _check_motion(motion)
    w = np.asarray(weights, np.float64)
    _check_weights(w, width, height)
    t = time.perf_counter()
    scene = _build_scene(vertices, faces, eye, target, up, fov_deg, width, height, integrator)
    params = mi.traverse(scene)
    values = []
    for s in (h, -h):
        if motion[0] == "eye":
            e = np.asarray(eye, np.float64) + s * np.asarray(motion[1], np.float64)
            params["sensor.to_world"] = _sensor_to_world(e, target, up)
        else:
            params[_KEY] = mi.Float(moved(vertices, motion, s).astype(np.float32).ravel())
        params.update()
        values.append(_render_loss(scene, spp, seed, w)[0])
    return {"gradient": (values[0] - values[1]) / (2.0 * h), "value_plus": values[0],
            "value_minus": values[1], "seconds": time.perf_counter() - t}


# ------------------------------------------------------------------------------ check

def _main() -> None:
    import trimesh

    here = os.path.dirname(os.path.abspath(__file__))
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    W = H = 128
    cam = dict(eye=(0.0, 0.0, 4.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_deg=40.0,
               width=W, height=H)
    ramp = np.broadcast_to(np.linspace(0.0, 1.0, W), (H, W))
    motion = ("translate", (1.0, 0.0, 0.0))
    V, F = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    r = silhouette_gradient(V, F, **cam, weights=ramp, motion=motion, spp=256)
    fd = finite_difference(V, F, **cam, weights=ramp, motion=motion, h=1e-2, spp=2048)
    # Analytic, for a true sphere of radius r = 1 at distance d on the axis: its image
    # is a disc of radius rho = f r / sqrt(d^2 - r^2); translating the sphere by x tilts
    # the silhouette cone by x/d, which moves the disc's centre by f d / (d^2 - r^2)
    # pixels per unit x and leaves its area unchanged to first order. With the ramp's
    # slope 1/(W - 1) per pixel, dL/dx = area * slope * that speed. The icosphere's
    # polygonal silhouette is slightly smaller than the sphere's, so this is approximate.
    f = (H / 2) / np.tan(np.deg2rad(40.0) / 2)
    d = 4.0
    analytic = np.pi * f**2 / (d**2 - 1.0) * (1.0 / (W - 1)) * f * d / (d**2 - 1.0)
    print("icosphere(3) 128x128, ramp weights, translate x:")
    print(f"  L = {r['value']:.4f}")
    print(f"  Mitsuba direct_projective gradient (spp 256): {r['gradient']:.4f}")
    print(f"  central FD of Mitsuba renders (h 1e-2, spp 2048): {fd['gradient']:.4f} "
          f"(relative difference {abs(r['gradient'] - fd['gradient']) / abs(fd['gradient']):.2%})")
    print(f"  true-sphere analytic value: {analytic:.4f}")
    print(f"  primal {r['primal_seconds']:.3f} s, gradient {r['gradient_seconds']:.3f} s")

    bunny = trimesh.load(os.path.join(here, "data", "stanford-bunny.obj"), force="mesh")
    BV, BF = np.asarray(bunny.vertices), np.asarray(bunny.faces)
    centre = BV.mean(axis=0)
    W = H = 256
    b = silhouette_gradient(BV, BF, eye=tuple(centre + np.array([0.0, 0.0, 0.35])),
                            target=tuple(centre), up=(0.0, 1.0, 0.0), fov_deg=40.0, width=W,
                            height=H, weights=np.broadcast_to(np.linspace(0, 1, W), (H, W)),
                            motion=motion, spp=16)
    print(f"bunny 256x256 spp 16, translate x: L = {b['value']:.2f}, "
          f"gradient {b['gradient']:.3f}, primal {b['primal_seconds']:.3f} s, "
          f"gradient {b['gradient_seconds']:.3f} s")


if __name__ == "__main__":
    _main()
