"""LIBERO's object categories as boxes the MJX JAX backend collides and `mjx.ray` renders.

Each category is a few boxes at real-world size (metres) and colour, in a body frame whose origin is
the centre of the object's bottom face (so an object rests on a surface at origin z = surface z) and
whose long footprint axis is x. Part 0 is the one colliding box (a bowl's or a basket's floor, a can's
body); the others are visual. What LIBERO renders from meshes (round bowls and cans, a mug's handle)
becomes boxes with the same footprint, height and colours, so the categories stay apart on the image
and in the point cloud. Only boxes: a manipulated object lives in a free "slot" whose geoms take the
category's sizes, positions and colours per world, so every category must have the same geom type.

    objects.CATEGORIES["akita_black_bowl"].parts -> (Part(size, pos, rgba, collide), ...)
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Part:
    size: tuple                 # box half extents
    pos: tuple                  # centre in the body frame
    rgba: tuple
    collide: bool = False
    yaw: float = 0.0            # rotation about the body z axis (fixture dividers; objects keep 0)


@dataclasses.dataclass(frozen=True)
class Region:
    """A region of a model: a box in its body frame whose bottom is the surface things rest on."""
    centre: tuple               # (x, y, z) of the box centre
    half: tuple                 # half extents; z spans the room above the surface
    place: tuple | None = None  # where the expert puts things (default: the box's bottom centre)
    front: bool = False         # reachable from the front only (inside a microwave, under a shelf board)

    @property
    def floor(self) -> float:
        return self.centre[2] - self.half[2]

    @property
    def place_point(self) -> tuple:
        return self.place if self.place is not None else (self.centre[0], self.centre[1], self.floor)


@dataclasses.dataclass(frozen=True)
class ObjectModel:
    parts: tuple                # Part 0 collides
    grasp: tuple                # the hand's grasp point in the body frame
    top: float                  # height of the surface an object put On this one rests on
    regions: dict = dataclasses.field(default_factory=dict)
    rim: tuple = (0.0, 0.0)     # walled objects: (x, y) of the walls' mid-planes, where the Panda's fingers
                                # straddle a wall (a bowl is wider than they open); (0, 0): grasp at `grasp`
    rim_walls: tuple = (True, True, True, True)   # which walls (+x, -x, +y, -y) the fingers may take (not
                                                  # the one a pan's handle leaves)

    @property
    def height(self) -> float:
        return max(p.pos[2] + p.size[2] for p in self.parts)

    @property
    def half_xy(self) -> tuple:
        """Footprint half extents of the colliding box."""
        return tuple(self.parts[0].size[:2])

    @property
    def grip(self) -> float:
        """Finger opening (each side) when this object is held: its narrower half width, at most 4 cm."""
        return float(min(min(self.half_xy), 0.04))


def _rgb(*c, a=1.0):
    return tuple(float(v) for v in c) + (a,)


def _walled(length, width, height, rgba, floor=0.004, wall=0.005, wall_rgba=None, extra=()):
    """Floor (colliding) + four visual walls: bowls, baskets, trays."""
    hx, hy, hz = length / 2, width / 2, height / 2
    wall_rgba = wall_rgba or rgba
    parts = (Part((hx, hy, floor), (0, 0, floor), rgba, collide=True),
             Part((wall, hy, hz), (hx - wall, 0, hz), wall_rgba), Part((wall, hy, hz), (-hx + wall, 0, hz), wall_rgba),
             Part((hx - 2 * wall, wall, hz), (0, hy - wall, hz), wall_rgba),
             Part((hx - 2 * wall, wall, hz), (0, -hy + wall, hz), wall_rgba)) + tuple(extra)
    inner = Region(centre=(0, 0, 2 * floor + hz), half=(hx - 2 * wall, hy - 2 * wall, hz))
    return parts, inner, (hx - wall, hy - wall)


def bowl(diameter, height, rgba, wall_rgba=None):
    parts, inner, rim = _walled(diameter, diameter, height, rgba, wall_rgba=wall_rgba)
    return ObjectModel(parts, grasp=(0, 0, 0.6 * height), top=2 * 0.004, rim=rim)


def plate(diameter, height, rgba, face_rgba):
    """A dish with a raised rim: the Panda lifts it by the rim (it is wider than the fingers open), at a height that
    keeps the fingertips off the table; the hand takes it at its centre."""
    face = Part((diameter / 2 - 0.015, diameter / 2 - 0.015, 0.0005), (0, 0, 0.0065), face_rgba)
    parts, _, rim = _walled(diameter, diameter, height, rgba, floor=0.003, wall=0.006, extra=(face,))
    return ObjectModel(parts, grasp=(0.0, 0.0, 0.0185), top=2 * 0.003, rim=rim)


def frypan(diameter, height, rgba, inside_rgba, handle_rgba):
    """A pan: a walled dish with a handle along +x; the Panda takes it by a wall other than the handle's."""
    inside = Part((diameter / 2 - 0.013, diameter / 2 - 0.013, 0.0005), (0, 0, 0.0065), inside_rgba)
    handle = Part((0.06, 0.013, 0.008), (diameter / 2 + 0.06, 0, 0.75 * height), handle_rgba)
    parts, _, rim = _walled(diameter, diameter, height, rgba, floor=0.003, wall=0.006, extra=(inside, handle))
    return ObjectModel(parts, grasp=(0, 0, 0.75 * height), top=2 * 0.003, rim=rim,
                       rim_walls=(False, True, True, True))


def solid(length, width, height, rgba, band=None, lid=None, cap=None, label_at=0.5):
    """A box-shaped item (carton, can, bottle, pack): colliding body + optional label band, lid, cap."""
    hx, hy, hz = length / 2, width / 2, height / 2
    parts = [Part((hx, hy, hz), (0, 0, hz), rgba, collide=True)]
    if band is not None:
        parts.append(Part((hx + 5e-4, hy + 5e-4, 0.2 * hz), (0, 0, 2 * hz * label_at), band))
    if lid is not None:
        parts.append(Part((0.9 * hx, 0.9 * hy, 0.002), (0, 0, 2 * hz + 0.002), lid))
    if cap is not None:
        (cx, cy, ch), crgba = cap
        parts.append(Part((cx, cy, ch / 2), (0, 0, 2 * hz + ch / 2), crgba))
    return parts


def _item(parts, grasp_frac=0.75):
    parts = tuple(parts)
    h = max(p.pos[2] + p.size[2] for p in parts)
    body_h = 2 * parts[0].size[2]
    return ObjectModel(parts, grasp=(0, 0, min(grasp_frac * body_h, h - 0.01)), top=body_h)


def mug(rgba, handle_rgba=None, band=None):
    d, h = 0.07, 0.08
    parts = [Part((d / 2, d / 2, h / 2), (0, 0, h / 2), rgba, collide=True),
             Part((0.013, 0.007, 0.026), (d / 2 + 0.012, 0, 0.05), handle_rgba or rgba),
             Part((d / 2 - 0.006, d / 2 - 0.006, 0.001), (0, 0, h + 0.001), _rgb(*(0.55 * np.array(rgba[:3]))))]
    if band is not None:
        parts.append(Part((d / 2 + 5e-4, d / 2 + 5e-4, 0.012), (0, 0, 0.065), band))
    return ObjectModel(tuple(parts), grasp=(0, 0, h - 0.015), top=h)


def book(rgba):
    l, w, t = 0.08, 0.06, 0.025
    parts = (Part((l / 2, w / 2, t / 2), (0, 0, t / 2), rgba, collide=True),
             Part((l / 2 - 0.004, w / 2 + 5e-4, t / 2 - 0.003), (0.003, 0, t / 2), _rgb(0.95, 0.93, 0.86)))
    return ObjectModel(parts, grasp=(0, 0, t - 0.008), top=t)


def _container(length, width, height, rgba, wall_rgba=None):
    parts, inner, rim = _walled(length, width, height, rgba, floor=0.005, wall=0.006, wall_rgba=wall_rgba)
    # a wall is pinched at 60% of its height, and at least 1.2 cm above the floor (the Panda's fingertips reach
    # about 1 cm below the pinch: a tray's 3 cm wall is pinched at 2.2 cm, not on its 1 cm floor)
    grasp_z = max(0.6 * height, 0.01 + 0.012)
    return ObjectModel(parts, grasp=(0, 0, grasp_z), top=0.01, regions={"contain_region": inner}, rim=rim)


RED, WHITE, SILVER, BLACK = _rgb(0.78, 0.12, 0.09), _rgb(0.95, 0.94, 0.9), _rgb(0.74, 0.75, 0.77), _rgb(0.08, 0.08, 0.08)

CATEGORIES: dict[str, ObjectModel] = {
    # bowls, plates, kitchenware
    "akita_black_bowl": bowl(0.09, 0.045, _rgb(0.09, 0.09, 0.1)),
    "white_bowl": bowl(0.1, 0.045, _rgb(0.93, 0.93, 0.9)),
    "glazed_rim_porcelain_ramekin": _item(solid(0.07, 0.07, 0.04, _rgb(0.93, 0.9, 0.82), band=_rgb(0.55, 0.33, 0.18),
                                                label_at=0.9)),
    "plate": plate(0.12, 0.022, _rgb(0.88, 0.88, 0.86), _rgb(0.97, 0.97, 0.95)),
    "chefmate_8_frypan": frypan(0.17, 0.04, _rgb(0.13, 0.13, 0.14), _rgb(0.24, 0.24, 0.26), _rgb(0.2, 0.16, 0.12)),
    "moka_pot": ObjectModel((Part((0.04, 0.04, 0.035), (0, 0, 0.035), SILVER, collide=True),
                             Part((0.035, 0.035, 0.035), (0, 0, 0.105), _rgb(0.8, 0.8, 0.82)),
                             Part((0.018, 0.018, 0.007), (0, 0, 0.147), BLACK),
                             Part((0.016, 0.007, 0.03), (-0.05, 0, 0.1), BLACK),
                             Part((0.011, 0.009, 0.011), (0.042, 0, 0.13), _rgb(0.8, 0.8, 0.82))),
                            grasp=(0, 0, 0.1), top=0.154),
    "porcelain_mug": mug(_rgb(0.95, 0.95, 0.93)),
    "red_coffee_mug": mug(_rgb(0.72, 0.1, 0.09)),
    "white_yellow_mug": mug(_rgb(0.95, 0.95, 0.92), handle_rgba=_rgb(0.95, 0.78, 0.15), band=_rgb(0.95, 0.78, 0.15)),
    "wine_bottle": _item(solid(0.07, 0.07, 0.18, _rgb(0.09, 0.27, 0.12), band=_rgb(0.9, 0.85, 0.7),
                               cap=((0.013, 0.013, 0.08), _rgb(0.09, 0.27, 0.12))), grasp_frac=0.7),
    # groceries (LIBERO-Object)
    "alphabet_soup": _item(solid(0.06, 0.06, 0.085, _rgb(0.8, 0.15, 0.1), band=WHITE, lid=SILVER)),
    "tomato_sauce": _item(solid(0.06, 0.06, 0.075, _rgb(0.62, 0.05, 0.05), band=_rgb(0.2, 0.5, 0.15), lid=SILVER)),
    "cream_cheese": _item(solid(0.085, 0.05, 0.03, _rgb(0.72, 0.8, 0.92), band=_rgb(0.1, 0.25, 0.6))),
    "butter": _item(solid(0.08, 0.045, 0.03, _rgb(0.96, 0.86, 0.36), band=_rgb(0.15, 0.3, 0.7))),
    "chocolate_pudding": _item(solid(0.07, 0.05, 0.04, _rgb(0.4, 0.22, 0.1), band=_rgb(0.95, 0.55, 0.15))),
    "ketchup": _item(solid(0.05, 0.035, 0.13, RED, band=WHITE, cap=((0.012, 0.012, 0.02), WHITE))),
    "bbq_sauce": _item(solid(0.05, 0.035, 0.12, _rgb(0.3, 0.12, 0.06), band=_rgb(0.9, 0.7, 0.2),
                             cap=((0.012, 0.012, 0.02), BLACK))),
    "salad_dressing": _item(solid(0.045, 0.045, 0.13, _rgb(0.82, 0.8, 0.5), band=_rgb(0.1, 0.45, 0.15),
                                  cap=((0.013, 0.013, 0.025), _rgb(0.1, 0.45, 0.15)))),
    "new_salad_dressing": _item(solid(0.05, 0.04, 0.13, _rgb(0.92, 0.66, 0.3), band=WHITE,
                                      cap=((0.013, 0.013, 0.022), _rgb(0.75, 0.1, 0.1)))),
    "milk": _item(solid(0.055, 0.055, 0.11, WHITE, band=_rgb(0.2, 0.4, 0.85), cap=((0.0275, 0.01, 0.015), WHITE))),
    "orange_juice": _item(solid(0.055, 0.055, 0.11, _rgb(0.98, 0.55, 0.1), band=WHITE,
                                cap=((0.0275, 0.01, 0.015), _rgb(0.98, 0.55, 0.1)))),
    "cookies": _item(solid(0.12, 0.08, 0.04, _rgb(0.85, 0.55, 0.15), band=_rgb(0.15, 0.25, 0.7))),
    # containers
    "basket": _container(0.24, 0.17, 0.08, _rgb(0.62, 0.46, 0.26), wall_rgba=_rgb(0.55, 0.4, 0.22)),
    "wooden_tray": _container(0.28, 0.2, 0.03, _rgb(0.68, 0.5, 0.3)),
    # study
    "black_book": book(_rgb(0.1, 0.1, 0.11)),
    "yellow_book": book(_rgb(0.95, 0.8, 0.15)),
}
