"""A synthetic indoor scene with known poses: render it, train on it, relocalize in it.

    python -m effloc.synth --out data/room [--format 7scenes|cambridge|colmap]
                           [--train-frames 600 --test-frames 200 --train-walks 4 --test-walks 2]
                           [--val-frames 100 --val-walks 1] [--seed 0] [--structure-seed N]

An 8 x 6 x 3 m room (floor, ceiling, four walls, furniture along the walls), every
surface textured with pictures that scikit-image ships, seen by a 640x480 pinhole
camera along smooth hand-held-like walks. Every frame's depth is written beside it
(7-Scenes' format: `frame-NNNNNN.depth.png`, 16-bit millimetres, registered to the
colour image) and the camera's intrinsics to `intrinsics.txt`, so a scene map for
geometric refinement can be built from the same folder (`effloc map build`); the
COLMAP and Cambridge layouts also get a sparse reconstruction (points3D.txt,
reconstruction.nvm) that the map builder checks the poses against.
Train and test walks are distinct (their own seeds) but wander over the same floor
space and look in every direction, as 7-Scenes' sequences do. Validation walks (7scenes layout, ValSplit.txt) come after
the test walks, so adding them leaves every train and test frame as it was; another
--seed is another room (other pictures, colours, furniture textures) and other walks,
built to the same structure: the same furniture in the same places and the same three
materials (brick walls, gravel floor, grass ceiling) tiled from the same corners, so
that a view of bare wall, floor or furniture is, for local features, the same view in
every seed's room (only its tint differs). --structure-seed builds another structure
(furniture moved, the materials swapped between surfaces, each tiling started
elsewhere): a room that is elsewhere for the geometry too, e.g. to test that a map
refuses images of another place.
Rendering is ray casting in numpy (no GPU, no OpenGL),
deterministic for a seed, one process per core.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from .data.frame import Frame
from .data.sfm import Point
from .data.layouts import WRITABLE, layout, write_dataset

ROOM = np.array([8.0, 6.0, 3.0])  # metres: x, y, z (z up, floor at z = 0)
# Where the camera may be: away from the walls and the furniture standing along them.
WALK_LOW = np.array([1.6, 1.6, 1.25])
WALK_HIGH = np.array([6.4, 4.4, 1.75])
TEXELS_PER_M = 160.0
NOISE_MARGIN = 64


@dataclass(frozen=True)
class Camera:
    width: int = 640
    height: int = 480
    fx: float = 525.0
    fy: float = 525.0

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2

    def as_colmap(self) -> tuple:
        return (self.width, self.height, self.fx, self.fy, self.cx, self.cy)


# --- textures -----------------------------------------------------------------------

def _pictures() -> list[np.ndarray]:
    """Photographs and scans that scikit-image installs with itself (no download),
    as float32 RGB in [0, 1]."""
    import skimage.data as d

    names = ["astronaut", "chelsea", "coffee", "rocket", "hubble_deep_field", "immunohistochemistry",
             "retina", "colorwheel", "camera", "coins", "moon", "page", "text", "clock", "cell", "logo"]
    pictures = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name in names:
            a = np.asarray(getattr(d, name)())
            if a.ndim == 2:
                a = np.repeat(a[..., None], 3, axis=2)
            pictures.append(a[..., :3].astype(np.float32) / 255.0)
    return pictures


def _materials() -> list[np.ndarray]:
    import skimage.data as d

    return [np.asarray(getattr(d, n)(), dtype=np.float32) / 255.0 for n in ("brick", "grass", "gravel")]


def _resize(img: np.ndarray, height: int, width: int) -> np.ndarray:
    channels = [np.asarray(Image.fromarray(img[..., c]).resize((width, height), Image.BILINEAR))
                for c in range(img.shape[2])]
    return np.stack(channels, axis=2)


def _tinted(grey: np.ndarray, colour, height: int, width: int, offset=(0, 0)) -> np.ndarray:
    """A greyscale material tiled over (height, width) texels in one colour, the tiling
    started `offset` (row, column) texels into the material."""
    oy, ox = offset[0] % grey.shape[0], offset[1] % grey.shape[1]
    reps = (math.ceil((height + oy) / grey.shape[0]), math.ceil((width + ox) / grey.shape[1]))
    tile = np.tile(grey, reps)[oy:oy + height, ox:ox + width]
    return (0.35 + 0.65 * tile)[..., None] * np.asarray(colour, np.float32)[None, None, :]


class Surface:
    """An axis-aligned rectangle's texture: texel (row, col) = (v, u) * TEXELS_PER_M from
    its corner, u and v two world axes."""

    def __init__(self, texture: np.ndarray, u_axis: int, v_axis: int, origin, flip_u=False, flip_v=False):
        self.texture = np.ascontiguousarray(texture, dtype=np.float32)
        self.tensor = torch.from_numpy(self.texture).permute(2, 0, 1)[None].contiguous()
        self.u_axis, self.v_axis = u_axis, v_axis
        self.origin = np.asarray(origin, np.float32)
        self.flip_u, self.flip_v = flip_u, flip_v

    def sample(self, points: np.ndarray) -> np.ndarray:
        h, w, _ = self.texture.shape
        u = (points[:, self.u_axis] - self.origin[self.u_axis]) * TEXELS_PER_M
        v = (points[:, self.v_axis] - self.origin[self.v_axis]) * TEXELS_PER_M
        if self.flip_u:
            u = (w - 1) - u
        if self.flip_v:
            v = (h - 1) - v
        # torch's grid_sample is bilinear sampling in C++, 3-4x numpy's four gathers.
        grid = torch.stack([torch.from_numpy(u * (2.0 / (w - 1)) - 1.0),
                            torch.from_numpy(v * (2.0 / (h - 1)) - 1.0)], dim=-1)[None, None]
        out = F.grid_sample(self.tensor, grid, mode="bilinear", padding_mode="border", align_corners=True)
        return out[0, :, 0].T.numpy()


def _wall_texture(length: float, rng, pictures, material, colour, offset=(0, 0)) -> np.ndarray:
    """A wall: a tinted material with framed pictures hung on it."""
    h, w = int(ROOM[2] * TEXELS_PER_M), int(length * TEXELS_PER_M)
    tex = _tinted(material, colour, h, w, offset)
    x = rng.uniform(0.2, 0.6)
    while x < length - 1.0:
        pic = pictures[rng.integers(len(pictures))]
        width_m = rng.uniform(0.8, 1.6)
        height_m = min(width_m * pic.shape[0] / pic.shape[1], 1.6)
        if x + width_m > length - 0.2:
            break
        bottom_m = rng.uniform(0.9, ROOM[2] - height_m - 0.15)
        ph, pw = int(height_m * TEXELS_PER_M), int(width_m * TEXELS_PER_M)
        r0 = h - int((bottom_m + height_m) * TEXELS_PER_M)
        c0 = int(x * TEXELS_PER_M)
        frame = 6
        tex[r0 - frame:r0 + ph + frame, c0 - frame:c0 + pw + frame] = rng.uniform(0.05, 0.3, 3)
        tex[r0:r0 + ph, c0:c0 + pw] = _resize(pic, ph, pw)
        x += width_m + rng.uniform(0.3, 0.9)
    return tex


# The furniture: (low corner, size) in metres. Cabinets, a table, a shelf, a column, a
# sofa along the walls, outside the walkable box.
FURNITURE = (
    ((0.2, 0.4, 0.0), (0.6, 1.4, 1.9)),
    ((2.2, 0.25, 0.0), (1.8, 0.7, 0.8)),
    ((5.3, 0.2, 0.0), (1.0, 0.5, 2.2)),
    ((7.2, 2.2, 0.0), (0.55, 0.55, 3.0)),
    ((7.1, 4.2, 0.0), (0.7, 1.2, 1.1)),
    ((3.0, 5.2, 0.0), (2.2, 0.6, 0.9)),
    ((0.3, 4.3, 0.0), (0.7, 0.7, 1.5)),
)
# How far --structure-seed moves a piece of furniture along x and y: every piece stays
# clear of the walkable box and inside the room.
FURNITURE_SHIFT_M = 0.35


@dataclass(frozen=True)
class Structure:
    """What a room is built of, apart from its pictures and colours: which material
    (index into `_materials()`: brick, grass, gravel) covers the walls, the floor and the
    ceiling, where each surface's tiling starts (texels), and where the furniture stands."""
    wall_material: int = 0
    floor_material: int = 2
    ceiling_material: int = 1
    offsets: tuple = ((0, 0),) * 6   # -x, +x, -y, +y walls, floor, ceiling
    box_offsets: tuple = ((0, 0),) * (6 * len(FURNITURE))
    furniture: tuple = FURNITURE

    @classmethod
    def random(cls, seed: int) -> Structure:
        """Another structure, drawn from its own stream (the room's `seed` still picks
        pictures and colours)."""
        rng = np.random.default_rng([seed, 0x5151])
        wall, floor, ceiling = (int(i) for i in rng.permutation(3))
        offsets = tuple((int(r), int(c)) for r, c in rng.integers(0, 512, (6, 2)))
        box_offsets = tuple((int(r), int(c)) for r, c in rng.integers(0, 512, (6 * len(FURNITURE), 2)))
        furniture = []
        for low, size in FURNITURE:
            shift = rng.uniform(-FURNITURE_SHIFT_M, FURNITURE_SHIFT_M, 2)
            x = float(np.clip(low[0] + shift[0], 0.05, ROOM[0] - size[0] - 0.05))
            y = float(np.clip(low[1] + shift[1], 0.05, ROOM[1] - size[1] - 0.05))
            furniture.append(((x, y, low[2]), size))
        return cls(wall, floor, ceiling, offsets, box_offsets, tuple(furniture))


@dataclass
class Box:
    low: np.ndarray
    high: np.ndarray
    surfaces: list  # 6: -x, +x, -y, +y, -z, +z


class Room:
    """The scene: a closed room (camera inside) and boxes standing in it."""

    def __init__(self, seed: int = 0, structure: Structure = Structure()):
        rng = np.random.default_rng(seed)
        pictures, materials = _pictures(), _materials()
        hue = lambda: rng.uniform(0.35, 1.0, 3)  # noqa: E731
        lx, ly, lz = ROOM
        st = structure
        wall = materials[st.wall_material]
        # Room faces in the order -x, +x, -y, +y, -z (floor), +z (ceiling). Walls are
        # textured left to right as seen from inside, rows top to bottom.
        self.room_surfaces = [
            Surface(_wall_texture(ly, rng, pictures, wall, hue(), st.offsets[0]), 1, 2, (0, 0, 0),
                    flip_v=True, flip_u=True),
            Surface(_wall_texture(ly, rng, pictures, wall, hue(), st.offsets[1]), 1, 2, (0, 0, 0), flip_v=True),
            Surface(_wall_texture(lx, rng, pictures, wall, hue(), st.offsets[2]), 0, 2, (0, 0, 0), flip_v=True),
            Surface(_wall_texture(lx, rng, pictures, wall, hue(), st.offsets[3]), 0, 2, (0, 0, 0),
                    flip_v=True, flip_u=True),
            Surface(self._floor(rng, materials[st.floor_material], pictures, st.offsets[4]), 0, 1, (0, 0, 0)),
            Surface(_tinted(materials[st.ceiling_material], hue(), int(ly * TEXELS_PER_M), int(lx * TEXELS_PER_M),
                            st.offsets[5]), 0, 1, (0, 0, 0)),
        ]
        self.boxes = [self._box(rng, pictures, materials, low, size, st.box_offsets[6 * i:6 * i + 6])
                      for i, (low, size) in enumerate(st.furniture)]
        self.light = np.array([lx / 2, ly / 2, lz - 0.2], np.float32)

    @staticmethod
    def _floor(rng, material, pictures, offset=(0, 0)) -> np.ndarray:
        h, w = int(ROOM[1] * TEXELS_PER_M), int(ROOM[0] * TEXELS_PER_M)
        tex = _tinted(material, rng.uniform(0.5, 0.9, 3), h, w, offset)
        for _ in range(3):  # rugs
            pic = pictures[rng.integers(len(pictures))]
            rh, rw = int(rng.uniform(1.0, 1.8) * TEXELS_PER_M), int(rng.uniform(1.2, 2.2) * TEXELS_PER_M)
            r0, c0 = rng.integers(0, h - rh), rng.integers(0, w - rw)
            tex[r0:r0 + rh, c0:c0 + rw] = _resize(pic, rh, rw) * 0.9
        return tex

    @staticmethod
    def _box(rng, pictures, materials, low, size, offsets=((0, 0),) * 6) -> Box:
        low = np.asarray(low, np.float32)
        high = low + np.asarray(size, np.float32)
        surfaces = []
        for axis in range(3):
            u_axis, v_axis = [a for a in range(3) if a != axis]
            for _side in (0, 1):
                extent_u, extent_v = high[u_axis] - low[u_axis], high[v_axis] - low[v_axis]
                th, tw = max(2, int(extent_v * TEXELS_PER_M) + 2), max(2, int(extent_u * TEXELS_PER_M) + 2)
                if rng.uniform() < 0.5:
                    tex = _resize(pictures[rng.integers(len(pictures))], th, tw)
                else:
                    tex = _tinted(materials[rng.integers(len(materials))], rng.uniform(0.3, 1.0, 3), th, tw,
                                  offsets[len(surfaces)])
                surfaces.append(Surface(tex, u_axis, v_axis, low, flip_v=(v_axis == 2)))
        return Box(low, high, surfaces)

    def render(self, rotation: np.ndarray, position: np.ndarray, camera: Camera, rng=None,
               with_depth: bool = False):
        """uint8 [H, W, 3] image of the camera at (camera-to-world rotation, centre); with
        `with_depth`, also each pixel's depth (its camera z, metres, float32 [H, W])."""
        h, w = camera.height, camera.width
        xs = (np.arange(w, dtype=np.float32) - camera.cx) / camera.fx
        ys = (np.arange(h, dtype=np.float32) - camera.cy) / camera.fy
        r = rotation.astype(np.float32)
        o = position.astype(np.float32)
        # Structure of arrays (one [H, W] array per axis): numpy's element-wise ops are
        # fast, its reductions over a length-3 axis are not.
        d = [r[a, 0] * xs[None, :] + r[a, 1] * ys[:, None] + r[a, 2] for a in range(3)]
        # No exact zeros, so 1/d is finite and no NaN (0 * inf) can appear below.
        d = [np.where(np.abs(v) < 1e-9, np.float32(1e-9), v) for v in d]
        inv = [1.0 / v for v in d]
        # Inside the room every ray leaves through one face: the nearest exit.
        size = ROOM.astype(np.float32)  # float64 scalars would promote every array
        exits = [np.where(d[a] > 0, (size[a] - o[a]) * inv[a], -o[a] * inv[a]) for a in range(3)]
        t = np.minimum(np.minimum(exits[0], exits[1]), exits[2])
        surface = np.empty(t.shape, np.int32)  # 0..5 room faces, then 6 per box
        for a in (2, 1, 0):
            hit = exits[a] == t
            surface[hit] = 2 * a + (d[a][hit] > 0)
        for b, box in enumerate(self.boxes):
            window = self._screen_window(box, r, o, camera)
            if window is None:
                continue
            rows, cols = window
            dw, iw = [v[rows, cols] for v in d], [v[rows, cols] for v in inv]
            tw, sw = t[rows, cols], surface[rows, cols]
            near, far = [], []
            for a in range(3):
                t1, t2 = (box.low[a] - o[a]) * iw[a], (box.high[a] - o[a]) * iw[a]
                near.append(np.minimum(t1, t2))
                far.append(np.maximum(t1, t2))
            t_near = np.maximum(np.maximum(near[0], near[1]), near[2])
            t_far = np.minimum(np.minimum(far[0], far[1]), far[2])
            hit = (t_near < t_far) & (t_near > 1e-4) & (t_near < tw)
            if not hit.any():
                continue
            tw[hit] = t_near[hit]  # views: these write into t and surface
            for a in (2, 1, 0):
                on_axis = hit & (near[a] == t_near)
                # Entering through the low face when the ray travels towards +axis.
                sw[on_axis] = 6 + 6 * b + 2 * a + (dw[a][on_axis] < 0)
        # The ray of pixel (u, v) is R [x, y, 1]: its camera z is 1, so the ray's
        # parameter at the hit is the pixel's depth.
        depth = t.copy() if with_depth else None
        t, surface = t.ravel(), surface.ravel()
        points = np.stack([o[a] + d[a].ravel() * t for a in range(3)], axis=1)
        colour = np.empty((len(t), 3), np.float32)
        normals = np.empty((len(t), 3), np.float32)
        all_surfaces = self.room_surfaces + [s for box in self.boxes for s in box.surfaces]
        for index in np.unique(surface):
            where = np.flatnonzero(surface == index)
            colour[where] = all_surfaces[index].sample(points[where])
            n = np.zeros(3, np.float32)
            face = index % 6 if index >= 6 else index
            # Room faces look inwards, box faces outwards.
            n[face // 2] = (-1.0 if face % 2 else 1.0) * (1.0 if index < 6 else -1.0)
            normals[where] = n
        to_light = self.light - points
        dist = np.sqrt(np.einsum("ij,ij->i", to_light, to_light))[:, None]
        lambert = np.clip(np.einsum("ij,ij->i", normals, to_light)[:, None] / dist, 0.0, 1.0)
        shade = 0.45 + 0.75 * lambert / (1.0 + 0.04 * dist**2)
        img = colour * (shade * 255.0)
        if rng is not None:
            # Sensor noise: a random window of one noise field (drawing 0.9 M normals
            # per frame would cost more than the ray casting).
            r0, c0 = rng.integers(0, NOISE_MARGIN, 2)
            img += self._noise(h, w)[r0:r0 + h, c0:c0 + w].reshape(-1, 3)
        img = np.clip(img, 0, 255).astype(np.uint8).reshape(h, w, 3)
        return (img, depth) if with_depth else img

    def _noise(self, h: int, w: int) -> np.ndarray:
        if getattr(self, "_noise_field", None) is None or self._noise_field.shape[:2] != (h + NOISE_MARGIN,
                                                                                            w + NOISE_MARGIN):
            gen = np.random.default_rng(12345)
            self._noise_field = gen.standard_normal((h + NOISE_MARGIN, w + NOISE_MARGIN, 3), dtype=np.float32) * 2.0
        return self._noise_field

    @staticmethod
    def _screen_window(box: Box, r: np.ndarray, o: np.ndarray, camera: Camera):
        """The pixel rectangle that `box` can cover, or None when it is out of view.
        A convex box in front of the camera projects inside its corners' bounding
        rectangle; a box reaching behind the camera may cover anything."""
        corners = np.array([[box.low[0] if i & 1 == 0 else box.high[0], box.low[1] if i & 2 == 0 else box.high[1],
                             box.low[2] if i & 4 == 0 else box.high[2]] for i in range(8)], np.float32)
        cam = (corners - o) @ r  # rows: corners in camera coordinates (R^T (X - o))
        if (cam[:, 2] <= 0.01).any():
            if (cam[:, 2] <= 0.01).all():
                return None
            return slice(None), slice(None)
        u = camera.fx * cam[:, 0] / cam[:, 2] + camera.cx
        v = camera.fy * cam[:, 1] / cam[:, 2] + camera.cy
        c0, c1 = max(0, int(np.floor(u.min()))), min(camera.width, int(np.ceil(u.max())) + 1)
        r0, r1 = max(0, int(np.floor(v.min()))), min(camera.height, int(np.ceil(v.max())) + 1)
        if c0 >= c1 or r0 >= r1:
            return None
        return slice(r0, r1), slice(c0, c1)


# --- walks ----------------------------------------------------------------------------

def _look_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world rotation of a camera (x right, y down, z forward) looking along
    yaw (about world z) and pitch (up positive), rolled about its optical axis."""
    forward = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = math.cos(roll), math.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    return np.stack([right, down, forward], axis=1)


def walk(seed: int, frames: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """A smooth hand-held walk: (rotation, centre) per frame. Positions are sums of
    slow sinusoids filling the walkable box; the heading turns steadily (one to two
    turns per walk) with wobble, so every walk sees every wall."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, frames)
    centre, half = (WALK_LOW + WALK_HIGH) / 2, (WALK_HIGH - WALK_LOW) / 2
    position = np.empty((frames, 3))
    for axis in range(3):
        f1, f2 = rng.uniform(1.0, 2.5), rng.uniform(2.5, 5.0)
        p1, p2 = rng.uniform(0, 2 * math.pi, 2)
        position[:, axis] = centre[axis] + half[axis] * (0.65 * np.sin(2 * math.pi * f1 * s + p1)
                                                          + 0.35 * np.sin(2 * math.pi * f2 * s + p2))
    turns = rng.uniform(1.0, 2.0) * rng.choice([-1.0, 1.0])
    yaw = rng.uniform(0, 2 * math.pi) + 2 * math.pi * turns * s + 0.6 * np.sin(2 * math.pi * rng.uniform(2, 4) * s
                                                                               + rng.uniform(0, 2 * math.pi))
    pitch = np.radians(12.0) * np.sin(2 * math.pi * rng.uniform(1, 3) * s + rng.uniform(0, 2 * math.pi)) - 0.05
    roll = np.radians(4.0) * np.sin(2 * math.pi * rng.uniform(2, 5) * s + rng.uniform(0, 2 * math.pi))
    return [(_look_rotation(yaw[i], pitch[i], roll[i]), position[i]) for i in range(frames)]


# --- writing a dataset ---------------------------------------------------------------

_worker_room: Room | None = None


def _init_worker(scene_seed: int, structure: Structure) -> None:
    global _worker_room
    torch.set_num_threads(1)  # one process per core already
    _worker_room = Room(scene_seed, structure)


def depth_path(image: Path) -> Path:
    """Where a frame's depth map lies: 7-Scenes' `frame-NNNNNN.depth.png` beside its
    `frame-NNNNNN.color.png`; in the other layouts `NAME.depth.png` beside `NAME.png`."""
    name = image.name
    stem = name.removesuffix(".color.png") if name.endswith(".color.png") else image.stem
    return image.with_name(f"{stem}.depth.png")


def write_depth(path: Path, depth: np.ndarray) -> None:
    """7-Scenes' depth format: 16-bit PNG of millimetres, registered to the colour
    image (pixel for pixel), 0 where there is no depth (beyond 65.535 m)."""
    mm = np.round(depth.astype(np.float64) * 1000.0)
    mm[~np.isfinite(mm) | (mm <= 0) | (mm > 65535)] = 0
    Image.fromarray(mm.astype(np.uint16)).save(path, compress_level=1)


def _render_job(job) -> None:
    path, rotation, position, camera, noise_seed = job
    img, depth = _worker_room.render(rotation, position, camera, np.random.default_rng(noise_seed), with_depth=True)
    # compress_level 1: PNG stays lossless, and writing costs a third of level 6.
    Image.fromarray(img).save(path, compress_level=1)
    write_depth(depth_path(path), depth)


def _split_frames(fmt: str, total: int, walks: int, first_walk: int, seed: int) -> list[Frame]:
    mod = layout(fmt)
    per_walk = [total // walks + (1 if i < total % walks else 0) for i in range(walks)]
    frames = []
    for i, count in enumerate(per_walk):
        sequence = mod.sequence_name(first_walk + i)
        for j, (rotation, position) in enumerate(walk(seed * 1000 + first_walk + i, count)):
            frames.append(Frame(image=Path(), name=mod.image_name(sequence, j), sequence=sequence,
                                rotation=rotation, position=position))
    return frames


# Points of the written reconstruction (COLMAP, Cambridge layouts): sampled per frame,
# each observed in the frames of its walk that follow, where its depth agrees.
POINTS_PER_FRAME = 24
POINT_FOLLOWERS = 3
DEPTH_AGREEMENT = 0.01


def observed_points(out: Path, frames: list[Frame], camera: Camera, seed: int) -> list[Point]:
    """A sparse reconstruction of the rendered frames, as SfM writes one: points lifted
    from each frame's depth map at random pixels, observed where they project in it and
    in the next POINT_FOLLOWERS frames of its walk whose depth there agrees (not
    occluded). Observations are exact (no detector noise)."""
    rng = np.random.default_rng(seed)
    depth = [np.asarray(Image.open(depth_path(out / f.name)), dtype=np.float64) / 1000.0 for f in frames]
    points = []
    for i, f in enumerate(frames):
        v, u = rng.integers(0, camera.height, POINTS_PER_FRAME), rng.integers(0, camera.width, POINTS_PER_FRAME)
        for uu, vv in zip(u, v):
            d = depth[i][vv, uu]
            if d <= 0:
                continue
            ray = np.array([(uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy, 1.0]) * d
            xyz = f.rotation @ ray + f.position
            point = Point(xyz=xyz, observations=[(i, float(uu), float(vv))])
            for j in range(i + 1, min(i + 1 + POINT_FOLLOWERS, len(frames))):
                g = frames[j]
                if g.sequence != f.sequence:
                    break
                p = g.rotation.T @ (xyz - g.position)
                if p[2] <= 1e-6:
                    continue
                pu, pv = camera.fx * p[0] / p[2] + camera.cx, camera.fy * p[1] / p[2] + camera.cy
                ru, rv = int(round(pu)), int(round(pv))
                if 0 <= ru < camera.width and 0 <= rv < camera.height and \
                        abs(depth[j][rv, ru] - p[2]) <= DEPTH_AGREEMENT * p[2]:
                    point.observations.append((j, float(pu), float(pv)))
            points.append(point)
    return points


INTRINSICS_FILE = "intrinsics.txt"


def write_intrinsics(root: Path, camera: Camera) -> None:
    """The pinhole camera every frame was rendered with, in the one-line form the map
    builder (`effloc map build`) reads: `width height fx fy cx cy` (pixels; cx, cy
    with the first pixel's centre at 0, OpenCV's convention)."""
    values = " ".join(f"{v:.6f}" if isinstance(v, float) else str(v) for v in camera.as_colmap())
    (Path(root) / INTRINSICS_FILE).write_text(
        "# width height fx fy cx cy (pixels; pixel centres at integers, OpenCV's convention)\n" + values + "\n")


def render_dataset(out: Path, fmt: str = "7scenes", *, train_frames: int = 600, test_frames: int = 200,
                   train_walks: int = 4, test_walks: int = 2, val_frames: int = 0, val_walks: int = 1,
                   seed: int = 0, camera: Camera = Camera(), workers: int | None = None,
                   progress: bool = True, structure_seed: int | None = None) -> dict:
    """Render the room's walks into `out` in layout `fmt`; return a summary. The room is
    built to the structure every seed shares unless `structure_seed` draws another."""
    if min(train_frames, test_frames, train_walks, test_walks) < 1:
        raise ValueError("every split needs at least one walk and one frame")
    if train_walks > train_frames or test_walks > test_frames or (val_frames and val_walks > val_frames):
        raise ValueError("more walks than frames")
    if val_frames and fmt != "7scenes":
        raise ValueError("validation walks are written in the 7scenes layout only (its ValSplit.txt)")
    out = Path(out)
    structure = Structure() if structure_seed is None else Structure.random(structure_seed)
    train = _split_frames(fmt, train_frames, train_walks, 1, seed)
    test = _split_frames(fmt, test_frames, test_walks, train_walks + 1, seed)
    # Last: the frames before keep their noise seeds, so train and test are unchanged.
    val = _split_frames(fmt, val_frames, val_walks, train_walks + test_walks + 1, seed) if val_frames else []
    frames = train + test + val
    for f in frames:
        (out / f.name).parent.mkdir(parents=True, exist_ok=True)
    jobs = [(out / f.name, f.rotation, f.position, camera, seed * 100003 + i) for i, f in enumerate(frames)]
    workers = workers or min(len(os.sched_getaffinity(0)), 8)
    started = time.perf_counter()
    from tqdm import tqdm

    with get_context("fork").Pool(workers, initializer=_init_worker,
                                   initargs=(seed, structure)) as pool:
        bar = tqdm(total=len(jobs), desc="rendering", unit="frame", disable=not progress, file=sys.stderr)
        for _ in pool.imap(_render_job, jobs, chunksize=4):
            bar.update()
        bar.close()
    seconds = time.perf_counter() - started
    points = observed_points(out, train + test, camera, seed) if fmt in ("colmap", "cambridge") else ()
    write_dataset(fmt, out, train, test, camera=camera.as_colmap(), val=val, points=points)
    write_intrinsics(out, camera)
    info = {"format": fmt, "seed": seed, "train_frames": len(train), "test_frames": len(test),
            "train_walks": train_walks, "test_walks": test_walks, "val_frames": len(val),
            "val_walks": val_walks if val else 0, "width": camera.width, "height": camera.height,
            "fx": camera.fx, "fy": camera.fy, "room_m": ROOM.tolist(), "render_seconds": round(seconds, 2),
            "frames_per_second": round(len(frames) / seconds, 1)}
    if structure_seed is not None:
        info["structure_seed"] = structure_seed
    (out / "synth.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m effloc.synth", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="dataset folder to write")
    parser.add_argument("--format", choices=sorted(WRITABLE), default="7scenes", help="layout (default 7scenes)")
    parser.add_argument("--train-frames", type=int, default=600)
    parser.add_argument("--test-frames", type=int, default=200)
    parser.add_argument("--train-walks", type=int, default=4)
    parser.add_argument("--test-walks", type=int, default=2)
    parser.add_argument("--val-frames", type=int, default=0,
                        help="held-out validation frames (ValSplit.txt), e.g. to calibrate the confidence")
    parser.add_argument("--val-walks", type=int, default=1)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--focal", type=float, default=525.0, help="focal length in pixels at 640x480 "
                        "(scaled with the width)")
    parser.add_argument("--seed", type=int, default=0, help="the room's pictures, colours and walks")
    parser.add_argument("--structure-seed", type=int,
                        help="build the room to another structure (furniture moved, materials swapped and "
                             "tiled from elsewhere); default: the structure every seed shares")
    parser.add_argument("--workers", type=int, help="render processes (default: one per core)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    focal = args.focal * args.width / 640
    try:
        info = render_dataset(args.out, args.format, train_frames=args.train_frames, test_frames=args.test_frames,
                              train_walks=args.train_walks, test_walks=args.test_walks,
                              val_frames=args.val_frames, val_walks=args.val_walks, seed=args.seed,
                              camera=Camera(args.width, args.height, focal, focal), workers=args.workers,
                              progress=not args.no_progress, structure_seed=args.structure_seed)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    val = f" + {info['val_frames']} val" if info["val_frames"] else ""
    print(f"wrote {info['train_frames']} train + {info['test_frames']} test{val} frames ({args.format}) to {args.out} "
          f"in {info['render_seconds']} s ({info['frames_per_second']} frames/s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
