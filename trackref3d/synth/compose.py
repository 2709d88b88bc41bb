"""Composing a SynthRef scene: which objects, where on the table, the room, and the camera path.

All coordinates are in the canonical scene frame (see :mod:`trackref3d.synth.groundtruth`):
metres, origin at the centre of the table top, +z up, +x right, +y away from the front.

- **Objects**: ``n`` categories drawn without replacement from the 13 of
  :data:`~trackref3d.synth.categories.CATEGORIES`, except that with probability
  ``duplicate_prob`` one category (two when ``n >= 8``) appears twice. Instances of one
  category differ in colour where the category has several, and often in size too.
- **Placement**: a random yaw, then rejection sampling of positions on the table so that
  footprints (circles around each object's widest extent) keep ``gap`` apart and ``margin``
  from the edges: objects never intersect. The table grows with the objects' total footprint.
- **Room**: a tiled floor 0.75 m below the top, four walls of different tints, table legs.
- **Cameras**: one orbit around the table in capture order (azimuth increases steadily, so
  consecutive views are a video-like path); distance and elevation vary smoothly along it;
  each camera looks at a point near the table centre. Every ``test_every``-th view (from the
  last of each group) is a test view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.scene.camera import Camera
from trackref3d.synth.categories import CATEGORIES, PALETTE, Model
from trackref3d.synth.surfels import Surfels, box, plane, yaw_matrix

TABLE_HEIGHT = 0.75
TABLE_THICKNESS = 0.035
TOP_INSET = 0.003
TABLE_COLOR = (0.74, 0.56, 0.36)
ROOM_HALF = 2.2
ROOM_HEIGHT = 2.6


@dataclass(frozen=True)
class PlacedObject:
    """One object of a composed scene (before it becomes Gaussians)."""

    id: int
    category: str
    color: str
    size_factor: float
    yaw_deg: float
    position: tuple[float, float]  # (x, y) of its local origin on the table
    surfels: Surfels  # in the scene frame
    rgb: np.ndarray  # (M, 3) per-surfel colour before shading

    @property
    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        return self.surfels.points.min(axis=0), self.surfels.points.max(axis=0)


@dataclass(frozen=True)
class Layout:
    objects: list[PlacedObject]
    table_size: tuple[float, float]  # (x, y) extent of the top


def choose_objects(rng: np.random.Generator, n: int, duplicate_prob: float = 0.85) -> list[tuple[str, str, float]]:
    """``n`` (category, colour, size factor) triples; see the module docs for the rule."""
    names = list(CATEGORIES)
    n_dup = 0
    if n >= 2 and rng.random() < duplicate_prob:
        n_dup = 2 if n >= 8 else 1
    distinct = n - n_dup
    if distinct > len(names):
        # More objects than categories: categories repeat as often as needed.
        cats = list(rng.permutation(names)) + list(rng.choice(names, distinct - len(names)))
    else:
        cats = list(rng.choice(names, distinct, replace=False))
    # Duplicate categories that allow two colours or two sizes (every category allows sizes).
    dup = list(rng.choice(cats, min(n_dup, len(cats)), replace=False)) if n_dup else []
    cats = cats + dup
    out: list[tuple[str, str, float]] = []
    used: dict[str, list[tuple[str, float]]] = {}
    for cat in cats:
        c = CATEGORIES[cat]
        taken = used.setdefault(cat, [])
        free = [col for col in c.colors if col not in {t[0] for t in taken}]
        color = str(rng.choice(free if free else c.colors))
        size = float(rng.uniform(0.0, 1.0))
        if taken:
            # A second instance: clearly smaller or larger (always when the colour repeats).
            prev = taken[0][1]
            if not free or rng.random() < 0.5:
                size = float(rng.uniform(0.75, 1.0)) if prev < 0.5 else float(rng.uniform(0.0, 0.25))
        taken.append((color, size))
        out.append((cat, color, size))
    order = rng.permutation(len(out))
    return [(str(out[i][0]), out[i][1], out[i][2]) for i in order]


def place_objects(
    rng: np.random.Generator,
    models: list[tuple[str, str, float, Model]],
    *,
    gap: float = 0.03,
    margin: float = 0.05,
    min_table: tuple[float, float] = (0.8, 0.6),
    tries: int = 4000,
) -> Layout:
    """Positions and yaws for the models on a table top just large enough for them."""
    radii = []
    for _, _, _, m in models:
        xy = m.surfels.points[:, :2]
        radii.append(float(np.linalg.norm(xy, axis=1).max()))
    footprint = sum(math.pi * (r + gap / 2) ** 2 for r in radii)
    # Objects cover at most about a third of the top; aspect 4:3.
    width = max(min_table[0], math.sqrt(3.0 * footprint * 4 / 3))
    depth = max(min_table[1], 0.75 * width)
    order = np.argsort(radii)[::-1]  # biggest first: easier to pack
    placed: dict[int, tuple[float, float, float]] = {}
    for i in order:
        r = radii[i]
        lim_x, lim_y = width / 2 - margin - r, depth / 2 - margin - r
        if lim_x <= 0 or lim_y <= 0:
            raise ConfigError(f"objects={len(models)}", f"a {models[i][0]} ({2 * r:.2f} m wide) does not fit on the table")
        for _ in range(tries):
            x, y = rng.uniform(-lim_x, lim_x), rng.uniform(-lim_y, lim_y)
            if all(math.hypot(x - px, y - py) >= r + pr + gap for px, py, pr in placed.values()):
                placed[int(i)] = (x, y, r)
                break
        else:
            raise ConfigError(
                f"objects={len(models)}",
                f"could not place {len(models)} objects on a {width:.2f} x {depth:.2f} m table without overlap",
            )
    objects = []
    for k, (cat, color, size, model) in enumerate(models):
        x, y, _ = placed[k]
        yaw = float(rng.uniform(0.0, 360.0))
        s = model.surfels.transformed(yaw_matrix(math.radians(yaw)), np.array([x, y, 0.0]))
        objects.append(PlacedObject(k + 1, cat, color, size, yaw, (x, y), s, model.colors(rng)))
    return Layout(objects, (width, depth))


def wood_texture(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(M, 3) wood-grain colours for points on the table top: stripes along x, warped."""
    phase = rng.uniform(0, 2 * math.pi)
    warp = 0.015 * np.sin(points[:, 0] * 7.0 + phase) + 0.006 * np.sin(points[:, 0] * 23.0)
    grain = 0.5 + 0.5 * np.sin((points[:, 1] + warp) * 160.0 + phase)
    tone = 0.86 + 0.14 * grain**3 + rng.normal(0, 0.02, len(points))
    return np.clip(np.asarray(TABLE_COLOR)[None] * tone[:, None], 0, 1)


#: Surfel spacings of the background (metres) at ``spacing_scale=1``: table top, table edges,
#: legs, floor, walls. The walls and floor are far and seen at a glancing angle: coarse is enough
#: at 160x120, and a finer scale keeps them gap-free at higher resolutions.
BACKGROUND_SPACINGS = {"top": 0.008, "edge": 0.01, "leg": 0.02, "floor": 0.06, "wall": 0.08}


def background_surfels(
    rng: np.random.Generator, table_size: tuple[float, float], *, spacing_scale: float = 1.0
) -> tuple[Surfels, np.ndarray]:
    """The table (textured top, edges, legs) and the room (tiled floor, tinted walls), with colours.

    ``spacing_scale`` multiplies every spacing of :data:`BACKGROUND_SPACINGS` (0.25: 16x the surfels).
    """
    w, d = table_size
    spacing = {k: v * spacing_scale for k, v in BACKGROUND_SPACINGS.items()}
    items: list[tuple[Surfels, np.ndarray]] = []
    # The top's Gaussians lie just below z = 0 so that objects' bottoms (at z = 0) are in front
    # of them seen from above: coplanar surfels would z-fight through bowls and mugs.
    top = plane((-w / 2, -d / 2, -TOP_INSET), (w, 0, 0), (0, d, 0), spacing["top"], rng)
    items.append((top, wood_texture(top.points, rng)))
    edge_color = np.asarray(TABLE_COLOR) * 0.8
    for origin, u in (
        ((-w / 2, -d / 2, -TABLE_THICKNESS), (w, 0, 0)),
        ((-w / 2, d / 2, -TABLE_THICKNESS), (w, 0, 0)),
        ((-w / 2, -d / 2, -TABLE_THICKNESS), (0, d, 0)),
        ((w / 2, -d / 2, -TABLE_THICKNESS), (0, d, 0)),
    ):
        e = plane(origin, u, (0, 0, TABLE_THICKNESS), spacing["edge"], rng)
        items.append((e, np.broadcast_to(edge_color, e.points.shape)))
    leg_h = TABLE_HEIGHT - TABLE_THICKNESS
    for sx in (-1, 1):
        for sy in (-1, 1):
            leg = box((0.05, 0.05, leg_h), spacing["leg"], rng)
            leg = leg.transformed(np.eye(3), np.array([sx * (w / 2 - 0.06), sy * (d / 2 - 0.06), -TABLE_HEIGHT]))
            items.append((leg, np.broadcast_to(edge_color * 0.85, leg.points.shape)))
    floor_z = -TABLE_HEIGHT
    floor = plane((-ROOM_HALF, -ROOM_HALF, floor_z), (2 * ROOM_HALF, 0, 0), (0, 2 * ROOM_HALF, 0), spacing["floor"], rng)
    tiles = (np.floor(floor.points[:, 0] / 0.5) + np.floor(floor.points[:, 1] / 0.5)) % 2
    floor_rgb = np.where(tiles[:, None] > 0, [[0.42, 0.40, 0.38]], [[0.55, 0.53, 0.50]])
    items.append((floor, floor_rgb))
    tints = ((0.78, 0.74, 0.66), (0.66, 0.72, 0.78), (0.76, 0.70, 0.72), (0.70, 0.76, 0.68))
    walls = (
        ((-ROOM_HALF, -ROOM_HALF), (2 * ROOM_HALF, 0)),
        ((-ROOM_HALF, ROOM_HALF), (2 * ROOM_HALF, 0)),
        ((-ROOM_HALF, -ROOM_HALF), (0, 2 * ROOM_HALF)),
        ((ROOM_HALF, -ROOM_HALF), (0, 2 * ROOM_HALF)),
    )
    for (corner, run), tint in zip(walls, tints):
        wall = plane((corner[0], corner[1], floor_z), (run[0], run[1], 0), (0, 0, ROOM_HEIGHT), spacing["wall"], rng)
        # A soft vertical gradient: darker near the floor.
        shade = 0.8 + 0.2 * (wall.points[:, 2] - floor_z) / ROOM_HEIGHT
        items.append((wall, np.asarray(tint)[None] * shade[:, None]))
    surfels = Surfels.concat([s for s, _ in items])
    colors = np.concatenate([np.asarray(c, np.float64).reshape(-1, 3) for _, c in items])
    return surfels, colors


def orbit_cameras(
    rng: np.random.Generator,
    n_views: int,
    width: int,
    height: int,
    table_size: tuple[float, float],
    *,
    fov_x_deg: float = 60.0,
    elevation_deg: tuple[float, float] = (28.0, 55.0),
    distance: tuple[float, float] = (0.65, 1.05),
) -> list[Camera]:
    """``n_views`` cameras along one orbit in capture order; ``distance`` is in table widths."""
    az0 = rng.uniform(0, 2 * math.pi)
    ph_r, ph_e, ph_t = rng.uniform(0, 2 * math.pi, 3)
    cams = []
    w = table_size[0]
    for i in range(n_views):
        s = i / n_views
        az = az0 + 2 * math.pi * s
        dist = w * (distance[0] + (distance[1] - distance[0]) * (0.5 + 0.5 * math.sin(2 * 2 * math.pi * s + ph_r)))
        elev = math.radians(
            elevation_deg[0] + (elevation_deg[1] - elevation_deg[0]) * (0.5 + 0.5 * math.sin(3 * 2 * math.pi * s + ph_e))
        )
        target = np.array([0.08 * w * math.cos(2 * math.pi * s + ph_t), 0.06 * w * math.sin(2 * math.pi * s + ph_t), 0.04])
        eye = target + dist * np.array([math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev)])
        cams.append(Camera.look_at(eye, target, up=(0.0, 0.0, 1.0), width=width, height=height, fov_x_deg=fov_x_deg))
    return cams


def split_views(n_views: int, test_every: int = 8) -> list[str]:
    """``"train"`` or ``"test"`` per view: views ``test_every - 1, 2 * test_every - 1, ...`` are test views."""
    if test_every <= 1:
        return ["train"] * n_views
    return ["test" if (i + 1) % test_every == 0 else "train" for i in range(n_views)]


__all__ = [
    "PALETTE",
    "Layout",
    "PlacedObject",
    "background_surfels",
    "choose_objects",
    "orbit_cameras",
    "place_objects",
    "split_views",
]
