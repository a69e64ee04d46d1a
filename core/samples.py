"""Built-in sample scenes as plain arrays, shared by the benchmark, the tests and the .blend generator.

Blender's axes: z up, the camera looks along +y. Each object is a dict with ``positions`` (V, 3)
metres, ``triangles`` (T, 3), ``reflectance`` (3,) and ``emission`` (3,) (one material per object).
"""

from __future__ import annotations

import numpy as np

from .scene import Scene

WHITE = (0.725, 0.71, 0.68)
RED = (0.63, 0.065, 0.05)
GREEN = (0.14, 0.45, 0.091)
LIGHT_RADIANCE = (17.0, 12.0, 4.0)
LIGHT_REFLECTANCE = (0.78, 0.78, 0.78)


def quad(corners, reflectance, emission=(0.0, 0.0, 0.0)):
    """An object of one quad: ``corners`` (4, 3) counter-clockwise seen from the lit side."""
    return {"positions": np.asarray(corners, float), "triangles": np.array([[0, 1, 2], [0, 2, 3]]),
            "reflectance": np.asarray(reflectance, float), "emission": np.asarray(emission, float)}


def box(centre, size, angle_deg, reflectance, bottom=False):
    """An axis-aligned box of ``size`` (3,) turned by ``angle_deg`` about z, standing at ``centre``.

    Faces point outwards; the bottom face is left out unless ``bottom`` (it would lie on the floor).
    """
    sx, sy, sz = (0.5 * np.asarray(size, float))
    x = np.array([-sx, sx, sx, -sx, -sx, sx, sx, -sx])
    y = np.array([-sy, -sy, sy, sy, -sy, -sy, sy, sy])
    z = np.array([-sz, -sz, -sz, -sz, sz, sz, sz, sz]) + sz
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    pos = np.stack([c * x - s * y, s * x + c * y, z], axis=1) + np.asarray(centre, float)
    faces = [[4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    if bottom:
        faces.append([3, 2, 1, 0])
    tris = np.array([[f[0], f[1], f[2]] for f in faces] + [[f[0], f[2], f[3]] for f in faces])
    return {"positions": pos, "triangles": tris, "reflectance": np.asarray(reflectance, float),
            "emission": np.zeros(3)}


def cornell_box():
    """The Cornell box after McGuire's "CornellBox-Original": a 2 m room, open at the front (-y).

    Returns a dict name -> object. The light is a 0.47 x 0.38 m quad 1 cm under the ceiling,
    radiance (17, 12, 4), emitting from both sides as Cycles does, reflectance 0.78.
    """
    h = 2.0
    objects = {
        "Floor": quad([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], WHITE),
        "Ceiling": quad([(-1, -1, h), (-1, 1, h), (1, 1, h), (1, -1, h)], WHITE),
        "BackWall": quad([(-1, 1, 0), (1, 1, 0), (1, 1, h), (-1, 1, h)], WHITE),
        "LeftWall": quad([(-1, -1, 0), (-1, 1, 0), (-1, 1, h), (-1, -1, h)], RED),
        "RightWall": quad([(1, -1, 0), (1, -1, h), (1, 1, h), (1, 1, 0)], GREEN),
        "ShortBox": box((0.33, -0.37, 0.0), (0.6, 0.6, 0.6), -17.0, WHITE, bottom=True),
        "TallBox": box((-0.33, 0.30, 0.0), (0.6, 0.6, 1.2), 17.0, WHITE, bottom=True),
        "Light": quad([(-0.24, -0.22, h - 0.01), (-0.24, 0.16, h - 0.01), (0.23, 0.16, h - 0.01),
                       (0.23, -0.22, h - 0.01)], LIGHT_REFLECTANCE, LIGHT_RADIANCE),
    }
    return objects


def scene_from_objects(objects, **scene_kwargs):
    """Concatenate a dict of objects into one ``Scene``; ``object_id`` follows the dict's order.

    Returns (scene, names) where names[i] is the name of object id i.
    """
    names = list(objects)
    pos, tris, refl, emit, oid = [], [], [], [], []
    offset = 0
    for i, name in enumerate(names):
        ob = objects[name]
        T = len(ob["triangles"])
        pos.append(ob["positions"])
        tris.append(np.asarray(ob["triangles"]) + offset)
        refl.append(np.broadcast_to(ob["reflectance"], (T, 3)))
        emit.append(np.broadcast_to(ob["emission"], (T, 3)))
        oid.append(np.full(T, i))
        offset += len(ob["positions"])
    scene = Scene(np.concatenate(pos), np.concatenate(tris), np.concatenate(refl), np.concatenate(emit),
                  object_id=np.concatenate(oid), **scene_kwargs)
    return scene, names


def cornell_box_scene(**scene_kwargs):
    """The Cornell box as one ``Scene`` and its object names."""
    return scene_from_objects(cornell_box(), **scene_kwargs)


def room(size, reflectance=WHITE, open_front=False):
    """The six inward-facing walls of a box room [0, sx] x [0, sy] x [0, sz] as separate objects."""
    sx, sy, sz = size
    walls = {
        "Floor": quad([(0, 0, 0), (sx, 0, 0), (sx, sy, 0), (0, sy, 0)], reflectance),
        "Ceiling": quad([(0, 0, sz), (0, sy, sz), (sx, sy, sz), (sx, 0, sz)], reflectance),
        "BackWall": quad([(0, sy, 0), (sx, sy, 0), (sx, sy, sz), (0, sy, sz)], reflectance),
        "LeftWall": quad([(0, 0, 0), (0, sy, 0), (0, sy, sz), (0, 0, sz)], reflectance),
        "RightWall": quad([(sx, 0, 0), (sx, 0, sz), (sx, sy, sz), (sx, sy, 0)], reflectance),
    }
    if not open_front:
        walls["FrontWall"] = quad([(0, 0, 0), (0, 0, sz), (sx, 0, sz), (sx, 0, 0)], reflectance)
    return walls


def computer_room():
    """A "computer room" after Nishita & Nakamae (1985): desks with monitors and towers in rows
    under six ceiling light panels (radiance 6, 1 cm under the ceiling), in a 6 x 5 x 3 m room."""
    objects = room((6.0, 5.0, 3.0), (0.7, 0.7, 0.65))
    desk_colour, screen, tower = (0.55, 0.4, 0.25), (0.05, 0.05, 0.06), (0.8, 0.8, 0.78)
    for i, x in enumerate((1.2, 3.0, 4.8)):
        for j, y in enumerate((1.2, 2.5, 3.8)):
            objects[f"Desk{i}{j}"] = box((x, y, 0.0), (1.2, 0.6, 0.75), 0.0, desk_colour, bottom=True)
            objects[f"Monitor{i}{j}"] = box((x, y + 0.1, 0.75), (0.45, 0.2, 0.35), 0.0, screen, bottom=True)
            objects[f"Tower{i}{j}"] = box((x + 0.45, y - 0.05, 0.0), (0.2, 0.45, 0.45), 0.0, tower, bottom=True)
    for i, x in enumerate((1.5, 3.0, 4.5)):
        for j, y in enumerate((1.6, 3.4)):
            objects[f"Panel{i}{j}"] = quad([(x - 0.3, y - 0.3, 2.99), (x - 0.3, y + 0.3, 2.99),
                                            (x + 0.3, y + 0.3, 2.99), (x + 0.3, y - 0.3, 2.99)],
                                           (0.8, 0.8, 0.8), (6.0, 6.0, 5.6))
    return objects
