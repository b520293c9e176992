"""Seeded worlds of the stress scenarios: textured rectangles and boxes (world frame z up, metres).

Each builder returns the faces of one world (:class:`synthetic.render.Face`); every face gets one of the scene's
textures at a random texel offset and a random brightness, so neighbouring faces differ and large faces do not
repeat visibly. Faces are one-sided: boxes face outwards, rooms inwards, grounds up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .render import Face, face_from_edges


@dataclass
class Builder:
    """Collects the faces of a world (a helper of the builders, not a result)."""

    rng: np.random.Generator
    """Picks textures, offsets and brightness."""
    textures: int
    """Number of textures to choose from."""
    faces: list[Face] = field(default_factory=list)
    """The faces so far."""

    def quad(
        self,
        origin,
        edge_u,
        edge_v,
        normal,
        tpm: float,
        label: str,
        texture: int | None = None,
        gain: float | None = None,
    ) -> None:
        """A rectangle from a corner ``(3,)`` and two orthogonal edges ``(3,)``, facing ``normal (3,)``."""
        o, eu, ev = (np.asarray(x, float) for x in (origin, edge_u, edge_v))
        if np.cross(eu, ev) @ np.asarray(normal, float) < 0:
            eu, ev = ev, eu
        tex = int(self.rng.integers(self.textures)) if texture is None else texture
        offset = tuple(float(x) for x in self.rng.uniform(0, 2048, 2))
        g = float(self.rng.uniform(0.75, 1.1)) if gain is None else gain
        self.faces.append(face_from_edges(o, eu, ev, tex, tpm, offset, g, label))  # type: ignore[arg-type]

    def box(
        self,
        centre: tuple[float, float],
        size: tuple[float, float, float],
        yaw: float,
        tpm: float,
        label: str,
        bottom_z: float = 0.0,
        with_bottom: bool = False,
    ) -> None:
        """A box standing at ``bottom_z`` on its footprint centred at ``centre = (x, y)``; ``size`` = length
        (along the yaw direction), width, height, metres. Sides get varied brightness like sun and shade."""
        ex = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        ey = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        ez = np.array([0.0, 0.0, 1.0])
        length, width, height = size
        p = np.array([centre[0], centre[1], bottom_z]) - 0.5 * length * ex - 0.5 * width * ey
        lx, wy, hz = length * ex, width * ey, height * ez
        tex = int(self.rng.integers(self.textures))
        base = float(self.rng.uniform(0.8, 1.05))
        shades = (1.0, 0.8, 0.9, 0.7)
        for (o, eu, n), shade in zip(
            [(p + lx, wy, ex), (p, wy, -ex), (p + wy, lx, ey), (p, lx, -ey)], shades, strict=True
        ):
            self.quad(o, eu, hz, n, tpm, label, tex if self.rng.random() < 0.5 else None, base * shade)
        self.quad(p + hz, lx, wy, ez, tpm, label, None, base * 1.1)
        if with_bottom:
            self.quad(p, lx, wy, -ez, tpm, label, None, base * 0.6)

    def ground(self, x0: float, y0: float, x1: float, y1: float, z: float, tile: float, tpm: float, label: str) -> None:
        """Upward-facing tiles of side ``tile`` over ``[x0, x1] x [y0, y1]`` at height ``z``."""
        for x in np.arange(x0, x1, tile):
            for y in np.arange(y0, y1, tile):
                w, h = min(tile, x1 - x), min(tile, y1 - y)
                self.quad(
                    (x, y, z), (w, 0, 0), (0, h, 0), (0, 0, 1), tpm, label, gain=float(self.rng.uniform(0.85, 1.0))
                )


def building_row(
    b: Builder,
    start: np.ndarray,
    direction: np.ndarray,
    outward: np.ndarray,
    length: float,
    heights: tuple[float, float] = (7.0, 22.0),
) -> None:
    """Buildings side by side along ``direction (3,)`` from ``start (3,)`` over ``length`` metres, their
    fronts on the line, extending away from the street along ``-outward``."""
    yaw = math.atan2(direction[1], direction[0])
    pos = 0.0
    while pos < length:
        w = float(b.rng.uniform(7.0, 16.0))
        depth = float(b.rng.uniform(9.0, 14.0))
        setback = float(b.rng.uniform(0.0, 1.2))
        h = float(b.rng.uniform(*heights))
        c = start + direction * (pos + w / 2) - outward * (setback + depth / 2)
        b.box((float(c[0]), float(c[1])), (w, depth, h), yaw, 160.0, "building")
        pos += w + (float(b.rng.uniform(1.0, 4.0)) if b.rng.random() < 0.2 else 0.0)


def street(rng: np.random.Generator, textures: int, corner: tuple[float, float], path_xy: np.ndarray) -> list[Face]:
    """A crossing of two streets, 22 m facade to facade: street 1 along x (through ``corner``), street 2 along y;
    buildings in the four blocks, road and sidewalk tiles, parked cars at the kerbs (none within 3.5 m of
    ``path_xy (M, 2)``, the car's path), poles; ground and distant terrain under everything."""
    b = Builder(rng, textures)
    xc, yc = corner
    hw = 11.0
    ex, ey = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    x_min, x_max, y_min, y_max = -40.0, xc + 140.0, yc - 80.0, yc + 220.0
    # blocks: (row start, direction, outward normal towards the street, length)
    for start, direction, outward, length in [
        ((xc - hw, yc - hw), -ex, ey, xc - hw - x_min),  # street 1, right side, before the crossing
        ((xc - hw, yc + hw), -ex, -ey, xc - hw - x_min),  # street 1, left side
        ((xc + hw, yc - hw), ex, ey, x_max - xc - hw),  # street 1, right side, past the crossing
        ((xc + hw, yc + hw), ex, -ey, x_max - xc - hw),
        ((xc - hw, yc + hw), ey, ex, y_max - yc - hw),  # street 2, both sides, both ways
        ((xc + hw, yc + hw), ey, -ex, y_max - yc - hw),
        ((xc - hw, yc - hw), -ey, ex, yc - hw - y_min),
        ((xc + hw, yc - hw), -ey, -ex, yc - hw - y_min),
    ]:
        building_row(b, np.array([start[0], start[1], 0.0]), direction, outward, length)
    road_tpm, walk_tpm = 120.0, 200.0
    b.ground(x_min, yc - hw + 3.5, x_max, yc + hw - 3.5, 0.0, 7.5, road_tpm, "road")
    b.ground(xc - hw + 3.5, y_min, xc + hw - 3.5, yc - hw + 3.5, 0.0, 7.5, road_tpm, "road")
    b.ground(xc - hw + 3.5, yc + hw - 3.5, xc + hw - 3.5, y_max, 0.0, 7.5, road_tpm, "road")
    for y0 in (yc - hw, yc + hw - 3.5):  # sidewalks of street 1, slightly raised, not across street 2
        b.ground(x_min, y0, xc - hw + 3.5, y0 + 3.5, 0.12, 20.0, walk_tpm, "sidewalk")
        b.ground(xc + hw - 3.5, y0, x_max, y0 + 3.5, 0.12, 20.0, walk_tpm, "sidewalk")
    for x0 in (xc - hw, xc + hw - 3.5):
        b.ground(x0, y_min, x0 + 3.5, yc - hw, 0.12, 20.0, walk_tpm, "sidewalk")
        b.ground(x0, yc + hw, x0 + 3.5, y_max, 0.12, 20.0, walk_tpm, "sidewalk")
    b.ground(x_min - 400, y_min - 400, x_max + 400, y_max + 400, -0.05, 200.0, 40.0, "terrain")
    # parked cars and poles along the kerbs, not in the crossing, not on the path
    kerb = hw - 3.5
    for along, fixed, axis in [(np.arange(x_min, x_max, 1.0), yc, 0), (np.arange(y_min, y_max, 1.0), xc, 1)]:
        for side in (-1.0, 1.0):
            pos = float(along[0])
            while pos < along[-1]:
                pos += float(rng.uniform(5.0, 14.0))
                lateral = fixed + side * (kerb - 1.1)
                c = (pos, lateral) if axis == 0 else (lateral, pos)
                near_crossing = abs(c[0] - xc) < hw + 4 and abs(c[1] - yc) < hw + 4
                clear = np.min(np.hypot(path_xy[:, 0] - c[0], path_xy[:, 1] - c[1])) > 3.5
                if not near_crossing and clear:
                    yaw = 0.0 if axis == 0 else math.pi / 2
                    b.box(
                        c,
                        (4.2, 1.8, 1.45),
                        yaw + float(rng.normal(0, 0.03)),
                        300.0,
                        "car",
                        bottom_z=0.25,
                        with_bottom=True,
                    )
                    pos += 4.5
                if rng.random() < 0.25:
                    pc = (pos, fixed + side * (kerb + 0.6)) if axis == 0 else (fixed + side * (kerb + 0.6), pos)
                    if not (abs(pc[0] - xc) < hw and abs(pc[1] - yc) < hw):
                        b.box(pc, (0.25, 0.25, 4.0), 0.0, 400.0, "pole", bottom_z=0.12)
    return b.faces


def highway(rng: np.random.Generator, textures: int, length: float) -> list[Face]:
    """A straight highway along +x (3 lanes, shoulders, a median barrier, the opposite carriageway) over a flat
    terrain, sparse roadside posts, signs and trees, and distant buildings and hills 250-1500 m away."""
    b = Builder(rng, textures)
    x0, x1 = -50.0, length + 600.0
    b.ground(x0, -7.0, x1, 8.5, 0.0, 10.0, 100.0, "road")
    b.ground(x0, 10.5, x1, 26.0, 0.0, 10.0, 100.0, "road")
    b.ground(x0, -60.0, x1, 80.0, -0.04, 25.0, 40.0, "terrain")  # near the road: small tiles, varied
    b.ground(x0 - 2000, -2000, x1 + 2000, 2000, -0.05, 250.0, 30.0, "terrain")
    b.box(((x0 + x1) / 2, 9.5), (x1 - x0, 0.5, 0.9), 0.0, 200.0, "barrier")
    x = x0
    while x < x1:
        x += float(rng.uniform(20.0, 60.0))
        b.box((x, -8.0), (0.15, 0.15, 1.2), 0.0, 600.0, "post")
        if rng.random() < 0.15:
            b.box((x + 5, -9.5), (0.3, 3.5, 2.2), 0.0, 250.0, "sign", bottom_z=2.5, with_bottom=True)
        if rng.random() < 0.5:
            side = -1.0 if rng.random() < 0.6 else 1.0
            y = side * float(rng.uniform(14.0, 60.0)) + (0.0 if side < 0 else 20.0)
            b.box(
                (x + float(rng.uniform(0, 20)), y),
                (3.0, 3.0, float(rng.uniform(4, 10))),
                float(rng.uniform(0, 3)),
                120.0,
                "tree",
            )
    placed = 0
    while placed < 40:
        dist = float(rng.uniform(250.0, 1500.0))
        ang = float(rng.uniform(-1.2, 1.2))
        c = (length / 2 + dist * math.cos(ang), dist * math.sin(ang))
        size = (float(rng.uniform(40, 250)), float(rng.uniform(40, 200)), float(rng.uniform(15, 90)))
        if abs(c[1]) < 0.75 * max(size[:2]) + 40.0:  # keep the road ahead open
            continue
        b.box(c, size, float(rng.uniform(0, math.pi)), 15.0, "far")
        placed += 1
    return b.faces


def desk(rng: np.random.Generator, textures: int) -> list[Face]:
    """A desk top 2.4 x 1.6 m (the plane z = 0, one face labelled ``desk``) with a few flat objects on it,
    over a floor 0.75 m below, in a room."""
    b = Builder(rng, textures)
    b.quad((-1.2, -0.8, 0.0), (2.4, 0, 0), (0, 1.6, 0), (0, 0, 1), 700.0, "desk", gain=1.0)
    for _ in range(5):
        c = (float(rng.uniform(-1.0, 1.0)), float(rng.uniform(-0.65, 0.65)))
        size = (float(rng.uniform(0.12, 0.3)), float(rng.uniform(0.1, 0.22)), float(rng.uniform(0.01, 0.04)))
        b.box(c, size, float(rng.uniform(0, math.pi)), 900.0, "object")
    b.quad((-4, -4, -0.75), (8, 0, 0), (0, 8, 0), (0, 0, 1), 200.0, "floor")
    for o, eu, n in [
        ((-4, -4, -0.75), (8, 0, 0), (0, 1, 0)),
        ((-4, 4, -0.75), (8, 0, 0), (0, -1, 0)),
        ((-4, -4, -0.75), (0, 8, 0), (1, 0, 0)),
        ((4, -4, -0.75), (0, 8, 0), (-1, 0, 0)),
    ]:
        b.quad(o, eu, (0, 0, 2.7), n, 200.0, "wall")
    return b.faces


def courtyard(rng: np.random.Generator, textures: int, path_xy: np.ndarray) -> list[Face]:
    """A 28 x 24 m courtyard: buildings on all four sides, paving, scattered crates, kiosks and posts (none
    within 1.5 m of ``path_xy (M, 2)``, the walk)."""
    b = Builder(rng, textures)
    ex, ey = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    hx, hy = 14.0, 12.0
    for start, direction, outward, length in [
        ((-hx, -hy), ex, ey, 2 * hx),
        ((hx, hy), -ex, -ey, 2 * hx),
        ((hx, -hy), ey, -ex, 2 * hy),
        ((-hx, hy), -ey, ex, 2 * hy),
    ]:
        building_row(b, np.array([start[0], start[1], 0.0]), direction, outward, length, (6.0, 16.0))
    b.ground(-hx - 2, -hy - 2, hx + 2, hy + 2, 0.0, 7.0, 250.0, "ground")
    b.ground(-300, -300, 300, 300, -0.05, 100.0, 40.0, "terrain")
    placed = 0
    while placed < 26:
        c = (float(rng.uniform(-hx + 1.5, hx - 1.5)), float(rng.uniform(-hy + 1.5, hy - 1.5)))
        kind = rng.random()
        if kind < 0.6:  # crates
            size = (float(rng.uniform(0.5, 1.5)), float(rng.uniform(0.5, 1.2)), float(rng.uniform(0.4, 1.2)))
        elif kind < 0.85:  # kiosks
            size = (float(rng.uniform(1.5, 3.0)), float(rng.uniform(1.5, 2.5)), float(rng.uniform(2.0, 3.0)))
        else:  # posts
            size = (0.2, 0.2, float(rng.uniform(2.0, 4.0)))
        if np.min(np.hypot(path_xy[:, 0] - c[0], path_xy[:, 1] - c[1])) < 1.5 + 0.5 * max(size[:2]):
            continue
        b.box(c, size, float(rng.uniform(0, math.pi)), 300.0, "object")
        placed += 1
    return b.faces


def room(rng: np.random.Generator, textures: int) -> list[Face]:
    """A room 8 x 6 x 2.7 m centred on the origin: floor, ceiling, four walls (facing in), furniture along the
    walls (shelves, cabinets, a sofa, boxes), a table in the middle, pictures on the walls."""
    b = Builder(rng, textures)
    hx, hy, h = 4.0, 3.0, 2.7
    b.quad((-hx, -hy, 0), (2 * hx, 0, 0), (0, 2 * hy, 0), (0, 0, 1), 250.0, "floor")
    b.quad((-hx, -hy, h), (2 * hx, 0, 0), (0, 2 * hy, 0), (0, 0, -1), 250.0, "ceiling")
    walls = [
        ((-hx, -hy, 0), (2 * hx, 0, 0), (0, 1, 0)),
        ((-hx, hy, 0), (2 * hx, 0, 0), (0, -1, 0)),
        ((-hx, -hy, 0), (0, 2 * hy, 0), (1, 0, 0)),
        ((hx, -hy, 0), (0, 2 * hy, 0), (-1, 0, 0)),
    ]
    for o, eu, n in walls:
        b.quad(o, eu, (0, 0, h), n, 300.0, "wall")
    b.box((0.0, 0.0), (1.2, 0.8, 0.75), float(rng.uniform(-0.3, 0.3)), 500.0, "table")
    # furniture against the walls: (position along the wall 0..1, depth, width, height)
    for o, eu, n in walls:
        o, eu, n = np.array(o, float), np.array(eu, float), np.array(n, float)
        wall_len = float(np.linalg.norm(eu))
        along = eu / wall_len
        pos = float(rng.uniform(0.3, 0.8))
        while pos < wall_len - 0.8:
            width = float(rng.uniform(0.6, 1.8))
            if pos + width > wall_len - 0.3:
                break
            depth, height = float(rng.uniform(0.35, 0.9)), float(rng.uniform(0.5, 2.1))
            c = o + along * (pos + width / 2) + n * (depth / 2 + 0.02)
            b.box(
                (float(c[0]), float(c[1])), (width, depth, height), math.atan2(along[1], along[0]), 500.0, "furniture"
            )
            if rng.random() < 0.7:  # a picture above it
                pc = o + along * (pos + width / 2) + n * 0.01
                pw, ph = min(width, 0.9), float(rng.uniform(0.4, 0.7))
                z0 = min(height + 0.15, h - ph - 0.1)
                b.quad(pc - along * pw / 2 + np.array([0, 0, z0]), along * pw, (0, 0, ph), n, 900.0, "picture")
            pos += width + float(rng.uniform(0.2, 1.2))
    return b.faces
