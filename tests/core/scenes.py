"""Small analytic test scenes built from quads, shared by the core tests."""

import numpy as np

import core
from core import samples


def quads_scene(quads, reflectance, emission, **kw):
    """A Scene from quads (Q, 4, 3) with per-quad reflectance (Q, 3) and emission (Q, 3)."""
    quads = np.asarray(quads, float)
    Q = len(quads)
    pos = quads.reshape(-1, 3)
    tris = np.concatenate([np.array([[0, 1, 2], [0, 2, 3]]) + 4 * q for q in range(Q)])
    refl = np.repeat(np.asarray(reflectance, float).reshape(Q, -1) * np.ones((Q, 3)), 2, axis=0)
    emit = np.repeat(np.asarray(emission, float).reshape(Q, -1) * np.ones((Q, 3)), 2, axis=0)
    extra = {k: (np.repeat(np.asarray(v), 2) if np.ndim(v) == 1 else v) for k, v in kw.items()}
    return core.Scene(pos, tris, refl, emit, object_id=np.repeat(np.arange(Q), 2), **extra)


def rect_z(x0, x1, y0, y1, z, up=True):
    """An axis-aligned rectangle at height z, its normal +z (up) or -z."""
    q = [(x0, y0, z), (x1, y0, z), (x1, y1, z), (x0, y1, z)]
    return q if up else q[::-1]


def unit_cube_faces(size=1.0):
    """The six inward-facing faces of a cube [0, size]^3: bottom, top, then four sides."""
    s = size
    return [
        rect_z(0, s, 0, s, 0, up=True),
        rect_z(0, s, 0, s, s, up=False),
        [(0, 0, 0), (0, 0, s), (s, 0, s), (s, 0, 0)],     # y = 0, normal +y
        [(0, s, 0), (s, s, 0), (s, s, s), (0, s, s)],     # y = s, normal -y
        [(0, 0, 0), (0, s, 0), (0, s, s), (0, 0, s)],     # x = 0, normal +x
        [(s, 0, 0), (s, 0, s), (s, s, s), (s, s, 0)],     # x = s, normal -x
    ]


def object_mean(sol, scene, obj, quantity="radiance"):
    """Area-weighted mean (3,) of an object's elements' values."""
    sel = scene.object_id[sol.element_triangle] == obj
    vals = sol.values(quantity)[sel]
    return (vals * sol.element_area[sel, None]).sum(axis=0) / sol.element_area[sel].sum()


def outgoing_power(sol):
    """Sum over elements of area x outgoing radiance (3,): W / pi, emission included."""
    return np.sum(sol.element_area[:, None] * sol.element_radiance, axis=0)


def parallel_rect_ff(a, b, h):
    """Point-to-parallel-rectangle form factor with the rectangle's corner above the point.

    The classic closed form (Howell's catalog B-3): a, b rectangle sides, h height; arrays ok.
    """
    X, Y = a / h, b / h
    sx, sy = np.sqrt(1 + X * X), np.sqrt(1 + Y * Y)
    return (X / sx * np.arctan(Y / sx) + Y / sy * np.arctan(X / sy)) / (2 * np.pi)


def point_to_rect(px, py, x0, x1, y0, y1, h):
    """Form factor from points (px, py) on z=0 facing up to the rectangle [x0,x1]x[y0,y1] at z=h,
    by superposition of corner rectangles (signed extents)."""
    def corner(x, y):
        return np.sign(x) * np.sign(y) * parallel_rect_ff(np.abs(x), np.abs(y), h)
    return (corner(x1 - px, y1 - py) - corner(x0 - px, y1 - py) - corner(x1 - px, y0 - py)
            + corner(x0 - px, y0 - py))


def tray_on_table():
    """(scene, names): a closed room; a table top, a tray (one quad, lit from above, its underside
    skipped as unlit) 1 mm over it, and 8 cm boxes standing on the tray, some reaching over its
    edges; an emissive ceiling panel."""
    grey = (0.6, 0.6, 0.6)
    objects = samples.room((3.0, 3.0, 2.5), grey)
    objects["Table"] = samples.quad([(0.8, 0.8, 0.72), (2.2, 0.8, 0.72), (2.2, 2.2, 0.72), (0.8, 2.2, 0.72)], grey)
    objects["Tray"] = samples.quad([(1.1, 1.3, 0.721), (1.9, 1.3, 0.721), (1.9, 1.7, 0.721), (1.1, 1.7, 0.721)],
                                   grey)
    for i, (x, y) in enumerate([(1.12, 1.4), (1.3, 1.32), (1.5, 1.5), (1.7, 1.69), (1.88, 1.45), (1.3, 1.6)]):
        objects[f"Box{i}"] = samples.box((x, y, 0.721), (0.08, 0.08, 0.08), 15.0 * i, grey, bottom=True)
    objects["Panel"] = samples.quad([(1.0, 1.0, 2.45), (1.0, 2.0, 2.45), (2.0, 2.0, 2.45), (2.0, 1.0, 2.45)],
                                    (0, 0, 0), (4.0, 4.0, 4.0))
    return samples.scene_from_objects(objects)


def room_beside_a_lit_roof(rho=0.75):
    """A closed 4 x 3 x 2.5 m room of albedo ``rho`` lit by its emitting ceiling, beside a 20 x 20 m
    emitting plane over it, facing away, that sees nothing (a sunlit roof): (scene, names), the
    room's six walls first. The plane's power is 17 x the room's and never meets another surface."""
    objs = samples.room((4.0, 3.0, 2.5), (rho, rho, rho))
    objs["Ceiling"]["emission"] = np.ones(3)
    objs["Roof"] = samples.quad([(-8, -8, 3.0), (12, -8, 3.0), (12, 12, 3.0), (-8, 12, 3.0)], (0.5, 0.5, 0.5),
                                (1.0, 1.0, 1.0))
    return samples.scene_from_objects(objs, two_sided=np.zeros(2 * len(objs), bool))
