"""The synthetic world's content: the primitives (boxes and spheres) of one sequence and the
procedural street that places them."""

from __future__ import annotations

import dataclasses

import numpy as np

from codeps_jax.classes import LABEL_DIVISOR, NUM_CLASSES
from codeps_jax.data.synthetic.materials import (ALBEDO, CLASS_ID, FACADE, FENCE, LEAVES, PERSON,
                                                 PLAIN, VEHICLE)
from codeps_jax.data.synthetic.styles import DomainStyle

# The colours things are drawn from (linear RGB in [0, 1]).
_BUILDING_COLOURS = np.array([
    (0.72, 0.66, 0.56), (0.55, 0.55, 0.56), (0.60, 0.36, 0.28), (0.82, 0.80, 0.76),
    (0.45, 0.42, 0.40), (0.70, 0.58, 0.42), (0.62, 0.66, 0.68)], np.float32)
_CAR_COLOURS = np.array([
    (0.08, 0.08, 0.09), (0.85, 0.85, 0.86), (0.55, 0.56, 0.58), (0.50, 0.06, 0.06),
    (0.06, 0.16, 0.45), (0.30, 0.32, 0.34), (0.75, 0.72, 0.62), (0.10, 0.30, 0.15)], np.float32)
_SIGN_COLOURS = np.array([(0.80, 0.10, 0.08), (0.05, 0.20, 0.65), (0.90, 0.75, 0.10)], np.float32)
_CLOTHES = np.array([(0.10, 0.10, 0.12), (0.60, 0.10, 0.12), (0.15, 0.25, 0.50), (0.70, 0.68, 0.60),
                     (0.30, 0.35, 0.20), (0.45, 0.30, 0.20)], np.float32)


@dataclasses.dataclass
class World:
    """All primitives of one sequence (boxes, then spheres), with per-primitive attributes."""

    box_lo: np.ndarray       # [Nb, 3] at frame 0
    box_hi: np.ndarray
    sph_c: np.ndarray        # [Ns, 3]
    sph_r: np.ndarray        # [Ns]
    cls: np.ndarray          # [P] uint8 (P = Nb + Ns)
    inst: np.ndarray         # [P] int32
    vel: np.ndarray          # [P, 3] metres per frame
    colour: np.ndarray       # [P, 3]
    pattern: np.ndarray      # [P] int
    param: np.ndarray        # [P, 2] pattern parameters (e.g. window pitch, floor height)


class _Builder:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.boxes: list[tuple] = []
        self.spheres: list[tuple] = []
        self.counters = {c: 0 for c in range(NUM_CLASSES)}

    def new_instance(self, cls_name: str) -> int:
        c = CLASS_ID[cls_name]
        self.counters[c] += 1
        k = (self.counters[c] - 1) % (LABEL_DIVISOR - 1) + 1   # 1..999, reused far apart
        return c * LABEL_DIVISOR + k

    def box(self, cls_name, lo, hi, colour, *, inst=0, vel=(0, 0, 0), pattern=PLAIN,
            param=(0.0, 0.0)):
        self.boxes.append((np.array(lo, np.float32), np.array(hi, np.float32), CLASS_ID[cls_name],
                           inst, np.array(vel, np.float32), np.array(colour, np.float32),
                           pattern, np.array(param, np.float32)))

    def sphere(self, cls_name, centre, radius, colour, pattern=LEAVES):
        self.spheres.append((np.array(centre, np.float32), float(radius), CLASS_ID[cls_name], 0,
                             np.zeros(3, np.float32), np.array(colour, np.float32), pattern,
                             np.zeros(2, np.float32)))

    def build(self) -> World:
        nb = len(self.boxes)
        items = self.boxes + self.spheres

        def col(j, shape, dtype):
            if not items:
                return np.zeros(shape, dtype)
            return np.array([it[j] for it in items], dtype).reshape(shape)

        return World(
            box_lo=np.array([b[0] for b in self.boxes], np.float32).reshape(nb, 3),
            box_hi=np.array([b[1] for b in self.boxes], np.float32).reshape(nb, 3),
            sph_c=np.array([s[0] for s in self.spheres], np.float32).reshape(-1, 3),
            sph_r=np.array([s[1] for s in self.spheres], np.float32),
            cls=col(2, (-1,), np.uint8), inst=col(3, (-1,), np.int32),
            vel=col(4, (-1, 3), np.float32), colour=col(5, (-1, 3), np.float32),
            pattern=col(6, (-1,), np.int32), param=col(7, (-1, 2), np.float32))


def _vary(rng, colour, amount=0.08):
    return np.clip(np.asarray(colour) * (1.0 + rng.uniform(-amount, amount, 3)), 0.0, 1.0)


def _add_car(b: _Builder, x: float, z: float, heading: int, speed: float, truck: bool):
    """A vehicle centred at (x, z) on the road; heading +1 drives along +Z, -1 along -Z."""
    rng = b.rng
    inst = b.new_instance("truck" if truck else "car")
    cls_name = "truck" if truck else "car"
    vel = (0.0, 0.0, heading * speed)
    colour = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))] if not truck else _vary(
        rng, (0.75, 0.74, 0.70), 0.15)
    if truck:
        length, width = rng.uniform(6.5, 9.0), rng.uniform(2.3, 2.5)
        cab_len, height = 2.0, rng.uniform(2.9, 3.5)
        front = z + heading * length / 2
        # cargo box and a lower cab in front of it
        zc0, zc1 = sorted((front - heading * cab_len, front))
        zb0, zb1 = sorted((front - heading * (cab_len + 0.2), z - heading * length / 2))
        b.box(cls_name, (x - width / 2, -height, zb0), (x + width / 2, -0.35, zb1), colour,
              inst=inst, vel=vel, pattern=VEHICLE, param=(0.0, 0.0))
        b.box(cls_name, (x - width / 2, -2.6, zc0), (x + width / 2, -0.3, zc1),
              _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))], inst=inst, vel=vel,
              pattern=VEHICLE, param=(1.0, 0.0))
        return
    length, width = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9)
    body_h, cabin_h = rng.uniform(0.75, 0.9), rng.uniform(0.55, 0.7)
    cabin_len = length * rng.uniform(0.5, 0.6)
    b.box(cls_name, (x - width / 2, -body_h - 0.15, z - length / 2),
          (x + width / 2, -0.15, z + length / 2), colour, inst=inst, vel=vel, pattern=VEHICLE,
          param=(0.0, 0.0))
    zc = z - heading * length * 0.05
    b.box(cls_name, (x - width / 2 + 0.08, -body_h - 0.15 - cabin_h, zc - cabin_len / 2),
          (x + width / 2 - 0.08, -body_h - 0.15, zc + cabin_len / 2), colour, inst=inst, vel=vel,
          pattern=VEHICLE, param=(1.0, 0.0))


def _add_person(b: _Builder, x: float, z: float, speed: float):
    rng = b.rng
    inst = b.new_instance("person")
    h = rng.uniform(1.55, 1.9)
    top = _CLOTHES[rng.integers(len(_CLOTHES))]
    b.box("person", (x - 0.25, -h, z - 0.17), (x + 0.25, 0.0, z + 0.17), top,
          inst=inst, vel=(0.0, 0.0, speed), pattern=PERSON, param=(h, 0.0))


def _add_cyclist(b: _Builder, x: float, z: float, speed: float, with_rider: bool):
    rng = b.rng
    bike = b.new_instance("two_wheeler")
    vel = (0.0, 0.0, speed)
    b.box("two_wheeler", (x - 0.25, -1.0, z - 0.85), (x + 0.25, 0.0, z + 0.85),
          _vary(rng, (0.15, 0.15, 0.18), 0.5), inst=bike, vel=vel)
    if with_rider:
        rider = b.new_instance("rider")
        b.box("rider", (x - 0.26, -1.75, z - 0.3), (x + 0.26, -1.0, z + 0.3),
              _CLOTHES[rng.integers(len(_CLOTHES))], inst=rider, vel=vel, pattern=PERSON,
              param=(1.75, 0.0))


def _add_tree(b: _Builder, x: float, z: float, scale: float = 1.0):
    rng = b.rng
    r = rng.uniform(1.4, 2.6) * scale
    trunk_h = rng.uniform(2.0, 3.2) * scale
    leaves = _vary(rng, ALBEDO["vegetation"], 0.25)
    b.box("vegetation", (x - 0.15, -trunk_h - r * 0.5, z - 0.15), (x + 0.15, 0.0, z + 0.15),
          (0.30, 0.22, 0.15))
    b.sphere("vegetation", (x, -trunk_h - r * 0.8, z), r, leaves)
    if rng.random() < 0.5:
        b.sphere("vegetation", (x + rng.uniform(-0.8, 0.8), -trunk_h - r * 1.4,
                                z + rng.uniform(-0.8, 0.8)), r * 0.7, _vary(rng, leaves, 0.1))


def _spaced(zs: np.ndarray, gap: float) -> np.ndarray:
    """Drops sorted positions closer than ``gap`` to the previous kept one."""
    kept: list[float] = []
    for z in zs.tolist():
        if not kept or z - kept[-1] >= gap:
            kept.append(z)
    return np.asarray(kept)


def generate_world(style: DomainStyle, z0: float, z1: float, rng: np.random.Generator) -> World:
    """Places everything along the road between z0 and z1 (metres)."""
    b = _Builder(rng)
    for side in (-1.0, 1.0):
        _add_facades(b, style, side, z0, z1)
        _add_roadside(b, style, side, z0, z1)
    _add_traffic(b, style, z0, z1)
    return b.build()


def _add_facades(b: _Builder, style: DomainStyle, side: float, z0: float, z1: float):
    """The buildings on one side of the road (side -1: left, +1: right) between z0 and z1."""
    rng = b.rng
    kerb = style.road_half_width + style.sidewalk_width
    # Facades: consecutive slots, each a building or a gap with greenery behind.
    z = z0
    while z < z1:
        width = rng.uniform(7.0, 22.0)
        if rng.random() < style.building_prob:
            setback = rng.uniform(*style.building_setback)
            depth = rng.uniform(8.0, 16.0)
            height = rng.uniform(*style.building_height)
            near = kerb + setback
            x0, x1 = sorted((side * near, side * (near + depth)))
            colour = _vary(rng, _BUILDING_COLOURS[rng.integers(len(_BUILDING_COLOURS))])
            pitch = rng.uniform(2.2, 3.4)
            floor = rng.uniform(2.8, 3.5)
            b.box("building", (x0, -height, z), (x1, 0.0, z + width), colour,
                  pattern=FACADE, param=(pitch, floor))
        z += width + (rng.uniform(2.0, 6.0) if rng.random() < 0.25 else rng.uniform(0, 0.3))


def _add_roadside(b: _Builder, style: DomainStyle, side: float, z0: float, z1: float):
    """Poles and signs, trees, hedges, fences, people, bikes and parked cars on one side."""
    rng = b.rng
    rw, sw = style.road_half_width, style.sidewalk_width
    kerb = rw + sw
    open_land = style.building_setback[0]      # metres of verge between the kerb and the facades
    # Street furniture and greenery, placed per metre by Poisson rates.
    for kind, rate in (("pole", 0.045), ("tree", style.tree_rate),
                       ("hedge", style.hedge_rate), ("fence", style.fence_rate),
                       ("person", style.person_rate), ("bike", style.cyclist_rate * 0.5),
                       ("parked", style.parked_rate)):
        count = rng.poisson(rate * (z1 - z0))
        zs = np.sort(rng.uniform(z0, z1, count))
        if kind in ("parked", "bike", "person"):
            zs = _spaced(zs, {"parked": 5.6, "bike": 2.0, "person": 0.8}[kind])
        for zz in zs:
            if kind == "pole":
                x = side * (rw + 0.4)
                h = rng.uniform(3.5, 6.0)
                b.box("pole", (x - 0.08, -h, zz - 0.08), (x + 0.08, 0.0, zz + 0.08),
                      _vary(rng, ALBEDO["pole"]))
                if rng.random() < 0.8:
                    s = rng.uniform(0.5, 0.8)
                    y = -rng.uniform(2.1, min(h, 3.0))
                    b.box("traffic_sign", (x - s / 2, y - s, zz - 0.13),
                          (x + s / 2, y, zz - 0.09),
                          _SIGN_COLOURS[rng.integers(len(_SIGN_COLOURS))])
            elif kind == "tree":
                if open_land > 2.0:       # suburb: trees on the verge between kerb and houses
                    x = side * (kerb + rng.uniform(0.8, open_land - 0.5))
                else:                     # city: street trees on the sidewalk
                    x = side * (rw + sw * 0.65)
                _add_tree(b, x, zz, 1.0 if open_land > 2.0 else 0.8)
            elif kind == "hedge":
                if open_land < 2.5:
                    continue
                x = side * (kerb + rng.uniform(0.5, min(5.0, open_land - 1.5)))
                length, h = rng.uniform(3.0, 12.0), rng.uniform(0.8, 2.2)
                x0, x1 = sorted((x, x + side * rng.uniform(0.8, 1.6)))
                b.box("vegetation", (x0, -h, zz), (x1, 0.0, zz + length),
                      _vary(rng, ALBEDO["vegetation"], 0.3), pattern=LEAVES)
            elif kind == "fence":
                x = side * (kerb + 0.3)
                length = rng.uniform(5.0, 25.0)
                x0, x1 = sorted((x, x + side * 0.06))
                b.box("fence", (x0, -rng.uniform(1.0, 1.6), zz), (x1, 0.0, zz + length),
                      _vary(rng, ALBEDO["fence"], 0.2), pattern=FENCE)
            elif kind == "person":
                x = side * (rw + rng.uniform(0.7, max(sw - 0.3, 0.8)))
                speed = rng.choice([0.0, rng.uniform(0.08, 0.16)]) * rng.choice([-1, 1])
                _add_person(b, x, zz, float(speed))
            elif kind == "bike":
                x = side * (rw + rng.uniform(0.5, max(sw - 0.3, 0.6)))
                _add_cyclist(b, x, zz, 0.0, with_rider=False)
            elif kind == "parked":
                x = side * (rw - 1.05)
                _add_car(b, x, zz, heading=int(side), speed=0.0,
                         truck=rng.random() < style.truck_fraction * 0.3)


def _add_traffic(b: _Builder, style: DomainStyle, z0: float, z1: float):
    """The moving vehicles and cyclists of the whole road."""
    rng = b.rng
    rw = style.road_half_width
    # Moving traffic, one speed per lane so that vehicles never drive through each other:
    # the oncoming lane (-Z), lead traffic in our lane that starts ahead of the camera and is
    # faster than it (+Z), and cyclists between the oncoming lane and the parked cars.
    span = z1 - z0 + 150.0
    oncoming = rng.uniform(0.7, 1.4)
    for zz in _spaced(np.sort(rng.uniform(z0, z1 + 150.0, rng.poisson(style.moving_rate * span))),
                      10.5):
        _add_car(b, -style.lane_x, zz, heading=-1, speed=oncoming,
                 truck=rng.random() < style.truck_fraction)
    lead = rng.uniform(1.45, 1.7)
    for zz in _spaced(np.sort(rng.uniform(14.0, z1, rng.poisson(style.moving_rate * 0.3 * z1))),
                      10.5):
        _add_car(b, style.lane_x, zz, heading=1, speed=lead, truck=False)
    bikes = rng.uniform(0.3, 0.6)
    for zz in _spaced(np.sort(rng.uniform(z0, z1, rng.poisson(style.cyclist_rate * (z1 - z0)))),
                      3.0):
        _add_cyclist(b, -(rw - 2.3), zz, -bikes, with_rider=True)
