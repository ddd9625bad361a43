"""LIBERO's fixtures (tables, cabinets, stove, microwave, wine rack, caddy, shelf) as boxes, articulated.

A fixture is a static root (a mocap body, so its pose comes from the BDDL region per initial state)
with visual and surface boxes, and articulated parts as child bodies with a slide or hinge joint:
the three drawers of a cabinet (named by LIBERO's regions: top_region / middle_region / bottom_region),
the microwave's door and the stove's knob. Frames: origin at the centre of the footprint on the table,
front towards local -y (LIBERO's placement convention: a fixture at +y has yaw 0 and faces the table
centre, one at -y has yaw pi). Joint values grow as a part opens / turns on. Open/close/on/off
thresholds follow LIBERO's articulated objects (drawer open beyond 14 cm, microwave door beyond 1.3
rad, stove on beyond 0.5 rad); closed/off are a few mm / hundredths of a radian from the joint limit.

    fixtures.FIXTURES["wooden_cabinet"].articulations["top_region"].handle -> grasp point (child frame)
"""

from __future__ import annotations

import dataclasses

import numpy as np

from geovla_jax.sim.objects import Part, Region, _rgb

FRONT = np.array([0.0, -1.0, 0.0])
HANDLE_BAR = 0.04               # m: half length of a cabinet drawer's handle bar (its handle_span keeps 1.2 cm
                                # from the ends: a finger's half width, 1.05 cm, stays on the bar)


@dataclasses.dataclass(frozen=True)
class Articulation:
    kind: str                   # "slide" | "hinge"
    pos: tuple                  # child body origin in the root frame (joint anchor for a hinge)
    axis: tuple                 # joint axis in the root frame (opening direction / rotation axis)
    range: tuple                # joint limits
    parts: tuple                # Parts in the child frame
    handle: tuple               # grasp point in the child frame
    open_above: float           # Open / TurnOn when q > this
    closed_below: float         # Close / TurnOff when q < this
    open_init: tuple            # q range for an initial (Open ...) / (Turnon ...)
    damping: float = 5.0
    handle_span: float = 0.0    # m either side of `handle`, along the child frame's x, the Panda may take it at


@dataclasses.dataclass(frozen=True)
class FixtureModel:
    parts: tuple                              # Parts of the root
    regions: dict                             # name -> Region (body: "root" or an articulation name)
    region_body: dict = dataclasses.field(default_factory=dict)   # region name -> articulation it moves with
    region_access: dict = dataclasses.field(default_factory=dict)  # region -> articulation that must be open
    articulations: dict = dataclasses.field(default_factory=dict)
    default_joint: str | None = None          # what (Open microwave_1) / (Turnon flat_stove_1) act on

    @property
    def height(self) -> float:
        return max(p.pos[2] + p.size[2] for p in self.parts)


def _cabinet(width, depth, height, wood, handle_rgba, levels=("top_region", "middle_region", "bottom_region")):
    hx, hy = width / 2, depth / 2
    board = 0.01
    parts = [Part((hx, hy, board), (0, 0, height - board), wood, collide=True),          # top (surface)
             Part((board, hy, height / 2 - board), (hx - board, 0, height / 2 - board), wood),
             Part((board, hy, height / 2 - board), (-hx + board, 0, height / 2 - board), wood),
             Part((hx - 2 * board, board, height / 2 - board), (0, hy - board, height / 2 - board), wood)]
    level_h = (height - 2 * board) / len(levels)
    light = _rgb(*np.clip(1.12 * np.array(wood[:3]), 0, 1))
    arts, regions, region_body = {}, {"top_side": Region((0, 0, height + 0.1), (hx - 0.02, hy - 0.02, 0.1))}, {}
    for k, name in enumerate(levels):
        z0 = height - 2 * board - (k + 1) * level_h          # bottom of this level
        ix, iy = hx - 2 * board - 0.004, hy - 0.015           # tray interior half extents
        drawer_parts = (Part((ix, iy, 0.005), (0, 0.005, 0.005), light, collide=True),
                        Part((hx - 0.003, 0.008, level_h / 2 - 0.004), (0, -hy + 0.002, level_h / 2), light),
                        Part((HANDLE_BAR, 0.012, 0.008), (0, -hy - 0.016, level_h / 2 + 0.01), handle_rgba))
        arts[name] = Articulation("slide", pos=(0, 0, z0), axis=tuple(FRONT), range=(0.0, 0.18), parts=drawer_parts,
                                  handle=(0, -hy - 0.02, level_h / 2 + 0.01), open_above=0.14, closed_below=0.005,
                                  open_init=(0.14, 0.16), damping=8.0, handle_span=HANDLE_BAR - 0.012)
        room = 0.5 * (level_h - 0.02)
        regions[name] = Region((0, 0.005, 0.01 + room), (ix - 0.005, iy - 0.005, room), place=(0, -iy + 0.07, 0.01))
        region_body[name] = name
    return FixtureModel(tuple(parts), regions, region_body, dict(region_body), arts)


def _stove():
    glass, rim = _rgb(0.07, 0.07, 0.08), _rgb(0.45, 0.45, 0.47)
    parts = (Part((0.15, 0.11, 0.0125), (0, 0, 0.0125), rim, collide=True),
             Part((0.14, 0.1, 0.0008), (0, 0.005, 0.0258), glass),
             Part((0.05, 0.05, 0.0008), (0, 0.01, 0.0268), _rgb(0.25, 0.05, 0.04)))      # burner (lit when on)
    knob = Articulation("hinge", pos=(0.11, -0.085, 0.026), axis=(0, 0, 1), range=(0.0, 2.1),
                        parts=(Part((0.012, 0.012, 0.01), (0, 0, 0.01), _rgb(0.15, 0.15, 0.15)),
                               Part((0.022, 0.005, 0.005), (0.022, 0, 0.018), _rgb(0.85, 0.85, 0.85))),
                        handle=(0.038, 0.0, 0.018), open_above=0.5, closed_below=0.05, open_init=(1.1, 1.6),
                        damping=0.3)
    return FixtureModel(parts, {"cook_region": Region((0, 0.01, 0.125), (0.11, 0.075, 0.1))},
                        articulations={"knob": knob}, default_joint="knob")


def _microwave():
    body, dark = _rgb(0.85, 0.85, 0.86), _rgb(0.12, 0.12, 0.13)
    w, d, h = 0.34, 0.26, 0.22
    hx, hy = w / 2, d / 2
    parts = (Part((hx, hy, 0.01), (0, 0, h - 0.01), body, collide=True),                   # top (surface)
             Part((hx, hy, 0.01), (0, 0, 0.01), body, collide=True),                         # floor (surface)
             Part((0.005, hy, h / 2), (-hx + 0.005, 0, h / 2), body),
             Part((0.04, hy, h / 2), (hx - 0.04, 0, h / 2), body),                          # control panel side
             Part((hx, 0.005, h / 2), (0, hy - 0.005, h / 2), body),
             Part((0.03, 0.002, 0.05), (hx - 0.04, -hy - 0.001, 0.14), dark))
    door_w = w - 0.08
    door = Articulation("hinge", pos=(-hx, -hy - 0.006, 0.0), axis=(0, 0, -1), range=(0.0, 2.1),
                        parts=(Part((door_w / 2, 0.006, h / 2 - 0.01), (door_w / 2, 0, h / 2), _rgb(0.25, 0.25, 0.28),
                                    collide=True),
                               Part((door_w / 2 - 0.03, 0.0065, h / 2 - 0.04), (door_w / 2 - 0.01, 0, h / 2), dark),
                               Part((0.008, 0.015, 0.05), (door_w - 0.02, -0.02, h / 2), _rgb(0.6, 0.6, 0.62))),
                        handle=(door_w - 0.02, -0.03, h / 2), open_above=1.3, closed_below=0.02,
                        open_init=(1.7, 2.0), damping=1.0)
    regions = {"heating_region": Region((-0.04, 0.0, 0.02 + 0.08), (0.09, 0.08, 0.08), front=True),
               "top_side": Region((0, 0, h + 0.1), (hx - 0.03, hy - 0.03, 0.1))}
    return FixtureModel(parts, regions, region_access={"heating_region": "door"}, articulations={"door": door},
                        default_joint="door")


def _wine_rack():
    wood = _rgb(0.5, 0.32, 0.18)
    parts = (Part((0.1, 0.07, 0.006), (0, 0, 0.104), wood, collide=True),
             Part((0.1, 0.07, 0.006), (0, 0, 0.006), wood),
             Part((0.008, 0.008, 0.05), (0.09, 0.06, 0.055), wood), Part((0.008, 0.008, 0.05), (-0.09, 0.06, 0.055), wood),
             Part((0.008, 0.008, 0.05), (0.09, -0.06, 0.055), wood), Part((0.008, 0.008, 0.05), (-0.09, -0.06, 0.055), wood),
             Part((0.1, 0.006, 0.012), (0, 0.064, 0.122), wood))
    return FixtureModel(parts, {"top_region": Region((0, 0, 0.11 + 0.15), (0.07, 0.045, 0.15))})


def _caddy():
    """Four compartments around a central pen cup: front (-y), back (+y), left (-x), right (+x)."""
    plastic, cup = _rgb(0.3, 0.33, 0.38), _rgb(0.22, 0.24, 0.28)
    s, h = 0.13, 0.06
    parts = [Part((s, s, 0.004), (0, 0, 0.004), plastic, collide=True),
             Part((0.004, s, h / 2), (s - 0.004, 0, h / 2), plastic), Part((0.004, s, h / 2), (-s + 0.004, 0, h / 2), plastic),
             Part((s, 0.004, h / 2), (0, s - 0.004, h / 2), plastic), Part((s, 0.004, h / 2), (0, -s + 0.004, h / 2), plastic),
             Part((0.035, 0.035, 0.05), (0, 0, 0.05), cup)]
    diag = 0.75 * s
    for k in range(4):
        ang = np.pi / 4 + k * np.pi / 2
        r = 0.035 * np.sqrt(2) + diag / 2
        parts.append(Part((diag / 2, 0.003, h / 2 - 0.005), (r * np.cos(ang), r * np.sin(ang), h / 2), plastic,
                          yaw=float(ang)))
    room = 0.06
    c = 0.085
    regions = {name: Region((x, y, 0.008 + room), (0.042, 0.042, room)) for name, (x, y) in {
        "front_contain_region": (0, -c), "back_contain_region": (0, c), "left_contain_region": (-c, 0),
        "right_contain_region": (c, 0)}.items()}
    return FixtureModel(tuple(parts), regions)


def _shelf():
    wood = _rgb(0.66, 0.48, 0.3)
    w, d, h = 0.32, 0.2, 0.3
    hx, hy, b = w / 2, d / 2, 0.01
    parts = (Part((hx, hy, b), (0, 0, h - b), wood, collide=True),                         # top board
             Part((hx - 0.01, hy, b), (0, 0, 0.15), wood, collide=True),                    # middle board
             Part((hx - 0.01, hy, b), (0, 0, b), wood, collide=True),                       # bottom board
             Part((0.01, hy, h / 2), (hx - 0.01, 0, h / 2), wood), Part((0.01, hy, h / 2), (-hx + 0.01, 0, h / 2), wood),
             Part((hx, 0.005, h / 2), (0, hy - 0.005, h / 2), wood))
    regions = {"top_side": Region((0, 0, h + 0.1), (hx - 0.03, hy - 0.03, 0.1)),
               "top_region": Region((0, -0.01, 0.16 + 0.065), (hx - 0.04, hy - 0.03, 0.065), front=True),
               "bottom_region": Region((0, -0.01, 0.02 + 0.06), (hx - 0.04, hy - 0.03, 0.06), front=True)}
    return FixtureModel(parts, regions)


FIXTURES: dict[str, FixtureModel] = {
    "wooden_cabinet": _cabinet(0.22, 0.2, 0.28, _rgb(0.52, 0.33, 0.18), _rgb(0.75, 0.7, 0.55)),
    "white_cabinet": _cabinet(0.24, 0.22, 0.3, _rgb(0.9, 0.9, 0.88), _rgb(0.35, 0.35, 0.37)),
    "flat_stove": _stove(),
    "microwave": _microwave(),
    "wine_rack": _wine_rack(),
    "desk_caddy": _caddy(),
    "wooden_two_layer_shelf": _shelf(),
}
# Table-like fixtures are the ground plane; only their colour differs.
TABLES = {"table": _rgb(0.62, 0.48, 0.33), "kitchen_table": _rgb(0.74, 0.71, 0.66),
          "living_room_table": _rgb(0.42, 0.28, 0.17), "study_table": _rgb(0.55, 0.43, 0.32),
          "floor": _rgb(0.58, 0.58, 0.6)}
