"""The built-in synthetic scene: a textured room rendered along hand-held trajectories.

``transcamp synth`` (and :func:`synthesize`) writes a scene in the 7Scenes layout so that the demo
and the tests run anywhere without downloads. Everything is procedural and deterministic for a
seed: the room (about 4 x 3 x 2.5 m, walls, floor, ceiling, a table, cabinets and boxes), the
textures (multi-scale noise, bricks, planks, tiles, posters, shapes and text, distinct per
surface), and the camera paths. Rendering is vectorised numpy ray casting against axis-aligned
planes and boxes with mip-mapped bilinear texture lookup (``cv2.remap``) and Lambertian shading.

World frame: z up, the room spans ``[0, 4] x [0, 3] x [0, 2.5]`` metres. Poses are
camera-to-world with OpenCV camera axes (x right, y down, z forward). See ``docs/synthetic.md``.

``--out`` must be new, empty, or hold the same render (its ``synth.json``, or the marker of a
render of it that was cut short); ``--force`` renders into any folder, first removing what an
earlier render wrote there, so that the folder holds only the scene ``synth.json`` describes.
"""

from __future__ import annotations

import io
import json
import math
import multiprocessing as mp
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from transcamp.errors import TransCampError
from transcamp.hardware import ENV_WORKERS, fork_guard, resolve_count
from transcamp.io import OutputKind, check_output, write_atomic_bytes, write_atomic_json, write_atomic_text
from transcamp.synth_textures import PIXELS_PER_METRE, make_texture

ROOM = (4.0, 3.0, 2.5)
MIP_LEVELS = 3
_PAD = 16
_ATLAS_WIDTH = 2048
FOCAL_AT_640 = 585.0  # 7Scenes' Kinect focal length for 640 px wide images
CAMERA_MARGIN = 0.9   # camera centres stay this far from the walls
CAMERA_HEIGHT = (1.35, 1.65)
LOOP_DEG_PER_FRAME = 1.5  # how far along the loop the camera moves per frame
NOISE_SIGMA = 1.5     # std of the per-frame Gaussian pixel noise (grey levels)


# --------------------------------------------------------------------------- scene description


@dataclass
class Box:
    """An axis-aligned box ``lo``..``hi`` (metres) with a texture style."""

    lo: np.ndarray
    hi: np.ndarray
    style: str
    name: str


@dataclass
class Scene:
    """Geometry, per-face texture parameters and the mip-mapped texture atlas.

    Face ids: ``2 * axis + side`` for the room (side 1 is the wall at the upper bound), then
    ``6 + 6 * b + 2 * axis + side`` for box ``b`` (side 1 is the face at ``hi[axis]``).
    """

    seed: int
    room: np.ndarray
    boxes: list[Box]
    normals: np.ndarray        # [F, 3] unit normals facing the free space
    u_axis: np.ndarray         # [F] world axis of texture x
    v_axis: np.ndarray         # [F]
    u_sign: np.ndarray         # [F] +-1
    v_sign: np.ndarray
    origin_u: np.ndarray       # [F] world coordinate where texture x = 0
    origin_v: np.ndarray
    extent: np.ndarray         # [F, 2] texture size in texels (w, h)
    offset: np.ndarray         # [F, 2] atlas position of texel (0, 0)
    atlas: list[np.ndarray] = field(repr=False)    # mip levels, HxWx3 float32 RGB
    lights: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    face_names: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        # atlas x = p[u_axis] * tex_scale[:, 0] + tex_shift[:, 0] (same for y with v), float32
        sign = np.stack([self.u_sign, self.v_sign], 1)
        origin = np.stack([self.origin_u, self.origin_v], 1)
        self.tex_scale = (sign * PIXELS_PER_METRE).astype(np.float32)
        self.tex_shift = (self.offset - 0.5 - origin * sign * PIXELS_PER_METRE).astype(np.float32)
        self.normals32 = self.normals.astype(np.float32)

    @property
    def num_faces(self) -> int:
        return len(self.normals)


def intrinsics(width: int, height: int) -> np.ndarray:
    """3x3 pinhole K for the rendered size (7Scenes' field of view; pixel centres at integers)."""
    f = FOCAL_AT_640 * width / 640.0
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- scene construction


def _place_boxes(rng: np.random.Generator) -> list[Box]:
    W, D, _ = ROOM
    boxes: list[Box] = []

    def free(lo, hi, gap=0.1):
        return all(np.any(lo[:2] > b.hi[:2] + gap) or np.any(hi[:2] < b.lo[:2] - gap) for b in boxes)

    # table in the middle: top slab and four legs
    tw, td = rng.uniform(1.0, 1.4), rng.uniform(0.6, 0.9)
    cx, cy = W / 2 + rng.uniform(-0.4, 0.4), D / 2 + rng.uniform(-0.25, 0.25)
    top_z = rng.uniform(0.70, 0.76)
    lo, hi = np.array([cx - tw / 2, cy - td / 2, top_z - 0.04]), np.array([cx + tw / 2, cy + td / 2, top_z])
    table = [Box(lo, hi, "planks", "table top")]
    for sx in (0, 1):
        for sy in (0, 1):
            x = lo[0] + 0.03 + sx * (tw - 0.1)
            y = lo[1] + 0.03 + sy * (td - 0.1)
            table.append(Box(np.array([x, y, 0.0]), np.array([x + 0.05, y + 0.05, lo[2]]), "plaster",
                             "table leg"))
    for k in range(2):  # one object on each half of the table
        ow, od, oh = rng.uniform(0.15, 0.35, size=3)
        ox = rng.uniform(*((lo[0] + 0.05, cx - ow - 0.02) if k == 0 else (cx + 0.02, hi[0] - ow - 0.05)))
        oy = rng.uniform(lo[1] + 0.05, hi[1] - od - 0.05)
        table.append(Box(np.array([ox, oy, top_z]), np.array([ox + ow, oy + od, top_z + oh]),
                         str(rng.choice(["plaster", "stripes", "tiles"])), "object on table"))
    boxes.append(Box(lo - np.array([0, 0, top_z - 0.04]), hi, "", "table footprint"))
    # tall cabinets against two different walls
    for wall in rng.permutation(4)[:2]:
        depth, width, height = rng.uniform(0.35, 0.45), rng.uniform(0.7, 1.2), rng.uniform(1.5, 2.1)
        along = W if wall < 2 else D
        s = rng.uniform(0.2, along - width - 0.2)
        if wall == 0:
            lo, hi = [s, 0.0, 0.0], [s + width, depth, height]
        elif wall == 1:
            lo, hi = [s, D - depth, 0.0], [s + width, D, height]
        elif wall == 2:
            lo, hi = [0.0, s, 0.0], [depth, s + width, height]
        else:
            lo, hi = [W - depth, s, 0.0], [W, s + width, height]
        lo, hi = np.array(lo), np.array(hi)
        if free(lo, hi):
            boxes.append(Box(lo, hi, str(rng.choice(["plaster", "stripes", "planks"])), "cabinet"))
    # low boxes on the floor
    for _ in range(60):
        if sum(b.name == "crate" for b in boxes) >= 5:
            break
        bw, bd, bh = rng.uniform(0.25, 0.6), rng.uniform(0.25, 0.6), rng.uniform(0.2, 0.7)
        x, y = rng.uniform(0.05, W - bw - 0.05), rng.uniform(0.05, D - bd - 0.05)
        lo, hi = np.array([x, y, 0.0]), np.array([x + bw, y + bd, bh])
        if free(lo, hi):
            boxes.append(Box(lo, hi, str(rng.choice(["plaster", "tiles", "stripes", "bricks"])), "crate"))
    boxes = [b for b in boxes if b.name != "table footprint"]
    return table + boxes


def _face_frame(axis: int, normal_sign: int) -> tuple[int, int, int, int]:
    """Texture axes (u_axis, u_sign, v_axis, v_sign) so that text reads correctly from outside."""
    if axis == 2:
        return 0, 1, 1, (-1 if normal_sign > 0 else 1)
    other = 1 - axis
    # u direction = (-n) x z_up
    n = np.zeros(3)
    n[axis] = normal_sign
    u = np.cross(-n, [0.0, 0.0, 1.0])
    return other, int(np.sign(u[other])), 2, -1


def build_scene(seed: int = 0) -> Scene:
    """Build the room, its objects and the texture atlas for a seed (deterministic)."""
    return _build_scene_cached(int(seed))


@lru_cache(maxsize=4)
def _build_scene_cached(seed: int) -> Scene:
    rng = np.random.default_rng([seed, 7])
    room = np.array(ROOM)
    boxes = _place_boxes(rng)
    wall_styles = list(rng.permutation(["bricks", "plaster", "stripes", "plaster"]))
    specs = []  # (lo, hi, axis, side, normal_sign, style, name)
    zero = np.zeros(3)
    for axis in range(3):
        for side in (0, 1):
            if axis == 2:
                style = "planks" if side == 0 else "tiles"
            else:
                style = str(wall_styles[2 * axis + side])
            specs.append((zero, room, axis, side, 1 if side == 0 else -1, style, f"room {'xyz'[axis]}{side}"))
    for b, box in enumerate(boxes):
        for axis in range(3):
            for side in (0, 1):
                specs.append((box.lo, box.hi, axis, side, -1 if side == 0 else 1, box.style,
                              f"{box.name} {b} {'xyz'[axis]}{side}"))
    F = len(specs)
    normals = np.zeros((F, 3))
    u_axis, v_axis = np.zeros(F, np.int64), np.zeros(F, np.int64)
    u_sign, v_sign = np.zeros(F), np.zeros(F)
    origin_u, origin_v = np.zeros(F), np.zeros(F)
    extent = np.zeros((F, 2))
    textures = []
    tex_rng = np.random.default_rng([seed, 11])
    for f, (lo, hi, axis, _side, ns, style, _) in enumerate(specs):
        normals[f, axis] = ns
        ua, us, va, vs = _face_frame(axis, ns)
        u_axis[f], u_sign[f], v_axis[f], v_sign[f] = ua, us, va, vs
        origin_u[f] = lo[ua] if us > 0 else hi[ua]
        origin_v[f] = lo[va] if vs > 0 else hi[va]
        wm, hm = hi[ua] - lo[ua], hi[va] - lo[va]
        child = np.random.default_rng(tex_rng.integers(0, 2**63))
        tex = make_texture(child, wm, hm, style)
        textures.append(tex)
        extent[f] = (tex.shape[1], tex.shape[0])
    atlas0, offset = _pack_atlas(textures)
    levels = [atlas0.astype(np.float32)]
    for _ in range(MIP_LEVELS - 1):
        levels.append(cv2.pyrDown(levels[-1]))
    W, D, H = ROOM
    lights = np.array([[W * 0.3, D * 0.4, H - 0.3], [W * 0.72, D * 0.62, H - 0.3], [W * 0.5, D * 0.1, 1.6]])
    return Scene(seed, room, boxes, normals, u_axis, v_axis, u_sign, v_sign, origin_u, origin_v, extent,
                 offset, levels, lights, [s[-1] for s in specs])


def _pack_atlas(textures: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Shelf-pack textures (each padded by edge reflection) into one atlas."""
    order = sorted(range(len(textures)), key=lambda i: -textures[i].shape[0])
    offset = np.zeros((len(textures), 2))
    x = y = shelf = 0
    placed = []
    for i in order:
        h, w = textures[i].shape[:2]
        pw, ph = w + 2 * _PAD, h + 2 * _PAD
        if x + pw > _ATLAS_WIDTH:
            x, y, shelf = 0, y + shelf, 0
        placed.append((i, x, y))
        offset[i] = (x + _PAD, y + _PAD)
        x += pw
        shelf = max(shelf, ph)
    height = y + shelf
    height += (-height) % (2 ** MIP_LEVELS)
    atlas = np.zeros((height, _ATLAS_WIDTH, 3), np.uint8)
    for i, x, y in placed:
        padded = cv2.copyMakeBorder(textures[i], _PAD, _PAD, _PAD, _PAD, cv2.BORDER_REFLECT)
        atlas[y:y + padded.shape[0], x:x + padded.shape[1]] = padded
    return atlas, offset


# --------------------------------------------------------------------------- trajectories


def look_rotation(forward: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world rotation (OpenCV axes) looking along ``forward`` with z up, rolled by ``roll``."""
    z = forward / np.linalg.norm(forward)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    return np.stack([x, y, z], axis=1)


def _smooth_path(rng: np.random.Generator, n: int, periods: tuple[float, float],
                 terms: int = 3) -> np.ndarray:
    """Sum of sinusoids in [-1, 1] (frame-rate independent: periods are in frames)."""
    i = np.arange(n, dtype=np.float64)
    amps = rng.uniform(0.3, 1.0, terms)
    amps /= amps.sum()
    out = np.zeros(n)
    for a in amps:
        out += a * np.sin(2 * np.pi * i / rng.uniform(*periods) + rng.uniform(0, 2 * np.pi))
    return out


def trajectory(seed: int, sequence: int, frames: int, num_train: int = 1) -> np.ndarray:
    """Camera-to-world 4x4 poses ``[frames, 4, 4]`` of hand-held sequence ``sequence`` (0-based).

    Like the 7Scenes captures, every sequence walks the same loop through the room (an ellipse
    around the table, ``LOOP_DEG_PER_FRAME`` of loop per frame) while looking inwards, with its
    own slow wobble of radius, height, heading (+-25 degrees), pitch and roll. Training sequences
    ``0..num_train-1`` start at evenly spread points of the loop and walk the same way, so that
    together they cover it;
    later (test) sequences start at random points and walk either way, so they revisit places
    seen in training from nearby positions and similar viewing directions.
    """
    rng = np.random.default_rng([seed, 3, sequence])
    W, D, _ = ROOM
    centre = np.array([W / 2, D / 2])
    semi = np.array([W / 2 - CAMERA_MARGIN, D / 2 - CAMERA_MARGIN])
    if sequence < num_train:
        phase0, direction = 2 * np.pi * sequence / max(num_train, 1) + rng.uniform(-0.1, 0.1), 1.0
    else:
        phase0, direction = rng.uniform(0, 2 * np.pi), (1.0 if rng.random() < 0.5 else -1.0)
    i = np.arange(frames)
    phase = phase0 + direction * np.radians(LOOP_DEG_PER_FRAME) * i
    radius = 1.0 + 0.06 * _smooth_path(rng, frames, (80, 200))
    xy = centre + semi * radius[:, None] * np.stack([np.cos(phase), np.sin(phase)], 1)
    lo_z, hi_z = CAMERA_HEIGHT
    z = (lo_z + hi_z) / 2 + (hi_z - lo_z) / 2 * _smooth_path(rng, frames, (100, 300))
    inward = np.arctan2(centre[1] - xy[:, 1], centre[0] - xy[:, 0])
    yaw = inward + np.radians(25.0) * _smooth_path(rng, frames, (90, 250))
    pitch = np.radians(-20.0) + np.radians(8.0) * _smooth_path(rng, frames, (100, 250))
    roll = np.radians(3.0) * _smooth_path(rng, frames, (40, 120), terms=4)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    for k in range(frames):
        fwd = np.array([math.cos(pitch[k]) * math.cos(yaw[k]), math.cos(pitch[k]) * math.sin(yaw[k]),
                        math.sin(pitch[k])])
        poses[k, :3, :3] = look_rotation(fwd, roll[k])
        poses[k, :3, 3] = (xy[k, 0], xy[k, 1], z[k])
    return poses


# --------------------------------------------------------------------------- rendering


@dataclass
class Render:
    """One rendered view: RGB image, z-depth in metres and the face id per pixel."""

    image: np.ndarray   # HxWx3 uint8 RGB
    depth: np.ndarray   # HxW float32 (distance along the optical axis)
    face: np.ndarray    # HxW int32


@lru_cache(maxsize=8)
def _pixel_rays(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    return np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)


def _box_rect(box: Box, R: np.ndarray, c: np.ndarray, K: np.ndarray, width: int, height: int):
    """Pixel rectangle (x0, x1, y0, y1) that contains the box's image, or None if it is behind."""
    corners = np.array([[box.lo[0] if i & 1 == 0 else box.hi[0], box.lo[1] if i & 2 == 0 else box.hi[1],
                         box.lo[2] if i & 4 == 0 else box.hi[2]] for i in range(8)])
    cam = (corners - c) @ R
    if np.all(cam[:, 2] <= 0):
        return None
    if np.any(cam[:, 2] <= 1e-3):
        return 0, width, 0, height
    uv = cam[:, :2] / cam[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
    x0, y0 = np.floor(uv.min(0)).astype(int) - 1
    x1, y1 = np.ceil(uv.max(0)).astype(int) + 2
    x0, x1 = max(x0, 0), min(x1, width)
    y0, y1 = max(y0, 0), min(y1, height)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, x1, y0, y1


def render(scene: Scene, K: np.ndarray, pose: np.ndarray, width: int, height: int,
           noise_rng: np.random.Generator | None = None) -> Render:
    """Ray-cast one view. ``pose``: 4x4 camera-to-world; ``noise_rng`` adds mild pixel noise."""
    R = np.asarray(pose[:3, :3], np.float64)
    c = np.asarray(pose[:3, 3], np.float64)
    rays = _pixel_rays(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    d = rays @ R.T.astype(np.float32)                     # world directions, camera-z component 1
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.float32(1.0) / d
    neg = d < 0
    # room: the first wall the ray leaves through (t is the z-depth since d_cam = (x, y, 1))
    depth = np.full((height, width), np.inf, np.float32)
    face = np.zeros((height, width), np.int32)
    for a in range(3):
        ta = np.where(neg[..., a], np.float32(c[a]), np.float32(scene.room[a] - c[a])) * np.abs(inv[..., a])
        closer = ta < depth
        np.copyto(depth, ta, where=closer)
        np.copyto(face, np.where(neg[..., a], 2 * a, 2 * a + 1), where=closer)
    # boxes: slab test inside each box's image rectangle
    with np.errstate(invalid="ignore"):
        for b, box in enumerate(scene.boxes):
            rect = _box_rect(box, R, c, K, width, height)
            if rect is None:
                continue
            ys, xs = slice(rect[2], rect[3]), slice(rect[0], rect[1])
            tnear = tfar = near_face = None
            for a in range(3):
                ia = inv[ys, xs, a]
                t1 = np.float32(box.lo[a] - c[a]) * ia
                t2 = np.float32(box.hi[a] - c[a]) * ia
                tmin, tmax = np.fmin(t1, t2), np.fmax(t1, t2)
                side = neg[ys, xs, a].astype(np.int32) + (6 + 6 * b + 2 * a)
                if a == 0:
                    tnear, tfar, near_face = tmin, tmax, side
                else:
                    upd = tmin > tnear
                    np.copyto(tnear, tmin, where=upd)
                    np.copyto(near_face, side, where=upd)
                    tfar = np.fmin(tfar, tmax)
            sub_depth = depth[ys, xs]
            hit = (tnear <= tfar) & (tnear > 0) & (tnear < sub_depth)
            np.copyto(sub_depth, tnear, where=hit)
            np.copyto(face[ys, xs], near_face, where=hit)
    p = c.astype(np.float32) + d * depth[..., None]
    f = face
    # atlas coordinates: texel = p[u_axis] * scale + offset (per face, precomputed)
    pu = np.take_along_axis(p, scene.u_axis[f][..., None], axis=-1)[..., 0]
    pv = np.take_along_axis(p, scene.v_axis[f][..., None], axis=-1)[..., 0]
    ax = pu * scene.tex_scale[f, 0] + scene.tex_shift[f, 0]
    ay = pv * scene.tex_scale[f, 1] + scene.tex_shift[f, 1]
    n = scene.normals32[f]
    # mip level from the texel footprint of one pixel (isotropic, widened at grazing angles)
    dnorm = np.sqrt(np.einsum("hwk,hwk->hw", d, d))
    cos = np.abs(np.einsum("hwk,hwk->hw", n, d)) / dnorm
    footprint = depth * dnorm * np.float32(PIXELS_PER_METRE / K[0, 0]) / np.sqrt(np.maximum(cos, 0.15))
    level = np.clip(np.log2(np.maximum(footprint, 1e-6)), 0, MIP_LEVELS - 1)
    colour = np.zeros((height, width, 3), np.float32)
    for lv, atlas in enumerate(scene.atlas):
        wgt = np.clip(1.0 - np.abs(level - lv), 0.0, 1.0)
        if not np.any(wgt > 0):
            continue
        s = np.float32(0.5 ** lv)
        sample = cv2.remap(atlas, (ax + 0.5) * s - 0.5, (ay + 0.5) * s - 0.5, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
        colour += wgt[..., None] * sample
    # Lambertian shading from point lights
    shade = np.full((height, width), 0.38, np.float32)
    for light in scene.lights.astype(np.float32):
        L = light - p
        r2 = np.einsum("hwk,hwk->hw", L, L)
        lam = np.maximum(np.einsum("hwk,hwk->hw", n, L), 0) / np.sqrt(r2)
        shade += 0.55 * lam / (1.0 + 0.12 * r2)
    img = colour * shade[..., None]
    if noise_rng is not None:
        img += noise_rng.standard_normal(img.shape, dtype=np.float32) * np.float32(NOISE_SIGMA)
    image = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    return Render(image, depth, face)


# --------------------------------------------------------------------------- writing a scene


def _check_args(num_sequences, frames_per_sequence, test_sequences, size) -> tuple[int, int]:
    if int(num_sequences) < 1:
        raise TransCampError(f"--sequences / num_sequences must be >= 1, got {num_sequences}")
    if int(frames_per_sequence) < 1:
        raise TransCampError(f"--frames / frames_per_sequence must be >= 1, got {frames_per_sequence}")
    if not 0 <= int(test_sequences) < int(num_sequences):
        raise TransCampError(f"--test-sequences / test_sequences must be in [0, {int(num_sequences) - 1}] "
                             f"(at least one training sequence), got {test_sequences}")
    try:
        width, height = (int(s) for s in size)
    except (TypeError, ValueError):
        raise TransCampError(f"size must be (width, height), got {size!r}") from None
    if width < 16 or height < 16:
        raise TransCampError(f"--width/--height must be >= 16 pixels, got {width}x{height}")
    return width, height


SCENE_FILES = ("TrainSplit.txt", "TestSplit.txt", "intrinsics.txt", "synth.json", "README.txt")
FRAME_SUFFIXES = (".color.png", ".depth.png", ".pose.txt")
PARTIAL = ".synth-partial.json"  # the parameters of a render under way (removed once synth.json is written)
RENDER_KEYS = ("seed", "num_sequences", "frames_per_sequence", "test_sequences", "width", "height", "depth", "noise")


def _render_key(meta: dict) -> tuple:
    """What makes two renders the same files: the :data:`RENDER_KEYS` of a ``synth.json``."""
    return tuple(bool(meta.get(k, k == "noise")) if k in ("depth", "noise") else meta.get(k) for k in RENDER_KEYS)


def render_folder(params: dict) -> OutputKind:
    """``--out`` of a render of ``params``: a folder that holds this render (complete or cut short)."""
    want = _render_key(params)

    def holds_it(folder: Path) -> bool:
        for name in ("synth.json", PARTIAL):
            try:
                have = json.loads((folder / name).read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            if isinstance(have, dict) and _render_key(have) == want:
                return True
        return False

    return OutputKind(f"this render ({', '.join(f'{k}={params[k]}' for k in RENDER_KEYS)})", folder=True,
                      accepts=holds_it)


def _clear_render(out: Path) -> None:
    """Remove what an earlier render wrote into ``out``: its frames would join the new sequences."""
    for seq in out.glob("seq-*"):
        if seq.is_dir():
            for f in seq.glob("frame-*"):
                if f.name.endswith(FRAME_SUFFIXES):
                    f.unlink()
            if not any(seq.iterdir()):
                seq.rmdir()
    for name in SCENE_FILES:
        (out / name).unlink(missing_ok=True)


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise TransCampError(f"cannot encode a {image.shape} {image.dtype} image as PNG")
    return data.tobytes()


def _matrix_text(matrix: np.ndarray, fmt: str, delimiter: str = " ") -> str:
    buffer = io.StringIO()
    np.savetxt(buffer, matrix, fmt=fmt, delimiter=delimiter)
    return buffer.getvalue()


def _write_frame(path_stem: Path, r: Render, pose: np.ndarray, depth: bool) -> None:
    write_atomic_bytes(str(path_stem) + ".color.png", _png(cv2.cvtColor(r.image, cv2.COLOR_RGB2BGR)))
    if depth:
        mm = np.clip(np.round(r.depth * 1000.0), 0, 65535).astype(np.uint16)
        write_atomic_bytes(str(path_stem) + ".depth.png", _png(mm))
    write_atomic_text(str(path_stem) + ".pose.txt", _matrix_text(pose, "%.9f", "\t"))


RENDER_CHUNK = 25  # frames per rendering task
_RENDER_JOB = None  # what the forked rendering workers read: set by synthesize for its pool's lifetime


def _render_chunk(job: tuple[int, int, int]) -> int:
    """Render and write frames ``i0 .. i1-1`` of sequence ``s``; returns how many."""
    s, i0, i1 = job
    scene, K, out, seed, frames_per_sequence, num_train, width, height, noise, depth = _RENDER_JOB
    poses = trajectory(seed, s, frames_per_sequence, num_train)
    for i in range(i0, i1):
        noise_rng = np.random.default_rng([seed, 5, s, i]) if noise else None
        _write_frame(out / f"seq-{s + 1:02d}" / f"frame-{i:06d}", render(scene, K, poses[i], width, height, noise_rng),
                     poses[i], depth)
    return i1 - i0


def synthesize(out_dir, seed: int = 0, num_sequences: int = 4, frames_per_sequence: int = 100,
               test_sequences: int = 1, size: tuple[int, int] = (341, 256), depth: bool = True,
               noise: bool = True, progress: bool = False, workers: int | None = None, force: bool = False) -> Path:
    """Render the synthetic scene into ``out_dir`` in the 7Scenes layout and return ``out_dir``.

    ``out_dir`` must be new, empty or hold this render (:func:`render_folder`), else ``force``.

    Frames render in ``workers`` forked processes (default: the usable cores, or
    ``$TRANSCAMP_WORKERS``); every frame's noise has its own seed, so the files are the same
    whatever the count.

    Writes ``seq-XX/frame-XXXXXX.{color.png,depth.png,pose.txt}`` (depth in millimetres, uint16,
    optional), ``TrainSplit.txt`` / ``TestSplit.txt`` (the last ``test_sequences`` sequences are
    test), ``intrinsics.txt`` (3x3 K of the rendered size), ``synth.json`` and ``README.txt``.
    """
    width, height = _check_args(num_sequences, frames_per_sequence, test_sequences, size)
    num_sequences, frames_per_sequence = int(num_sequences), int(frames_per_sequence)
    test_sequences, seed = int(test_sequences), int(seed)
    params = {"seed": seed, "num_sequences": num_sequences, "frames_per_sequence": frames_per_sequence,
              "test_sequences": test_sequences, "width": width, "height": height, "depth": bool(depth),
              "noise": bool(noise)}
    out = check_output(out_dir, "--out", render_folder(params), force=force)
    out.mkdir(parents=True, exist_ok=True)
    _clear_render(out)
    write_atomic_json(out / PARTIAL, params)
    start = time.perf_counter()
    scene = build_scene(seed)
    K = intrinsics(width, height)
    num_train = num_sequences - test_sequences
    total = num_sequences * frames_per_sequence
    jobs = [(s, i0, min(i0 + RENDER_CHUNK, frames_per_sequence)) for s in range(num_sequences)
            for i0 in range(0, frames_per_sequence, RENDER_CHUNK)]
    for s in range(num_sequences):
        (out / f"seq-{s + 1:02d}").mkdir(exist_ok=True)
    global _RENDER_JOB
    _RENDER_JOB = (scene, K, out, seed, frames_per_sequence, num_train, width, height, noise, depth)
    bar = tqdm(total=total, unit="frame", desc="rendering", disable=not progress)
    try:
        workers = min(resolve_count(workers, ENV_WORKERS, "--workers"), len(jobs))
        if workers > 1:
            with fork_guard(), mp.get_context("fork").Pool(workers) as pool:
                for done in pool.imap_unordered(_render_chunk, jobs):
                    bar.update(done)
        else:
            for job in jobs:
                bar.update(_render_chunk(job))
    finally:
        _RENDER_JOB = None
        bar.close()
    train = [f"sequence{s + 1}" for s in range(num_train)]
    test = [f"sequence{s + 1}" for s in range(num_train, num_sequences)]
    write_atomic_text(out / "TrainSplit.txt", "".join(f"{n}\n" for n in train))
    write_atomic_text(out / "TestSplit.txt", "".join(f"{n}\n" for n in test))
    write_atomic_text(out / "intrinsics.txt", _matrix_text(K, "%.6f"))
    meta = {
        "generator": "transcamp.synth", "seed": seed, "num_sequences": num_sequences,
        "frames_per_sequence": frames_per_sequence, "test_sequences": test_sequences,
        "width": width, "height": height, "units": "m", "pose": "camera-to-world, OpenCV camera axes",
        "world": "z up; room [0,W]x[0,D]x[0,H]", "room_m": list(ROOM), "K": K.tolist(),
        "depth": "frame-XXXXXX.depth.png, uint16 millimetres along the optical axis" if depth else None,
        "noise": bool(noise), "train": train, "test": test, "render_seconds": round(time.perf_counter() - start, 2),
    }
    write_atomic_text(out / "README.txt",
                      "Synthetic TransCamP scene (transcamp synth): a procedurally textured room rendered along\n"
                      "hand-held trajectories, in the 7Scenes layout. Poses are 4x4 camera-to-world matrices in\n"
                      "metres (OpenCV camera axes: x right, y down, z forward); intrinsics.txt is the 3x3 K of the\n"
                      f"{width}x{height} images. Seed {seed}; see synth.json.\n")
    write_atomic_json(out / "synth.json", meta)
    (out / PARTIAL).unlink()
    return out


# --------------------------------------------------------------------------- command line


def configure_parser(parser) -> None:
    parser.add_argument("--out", required=True, help="output directory (7Scenes layout)")
    parser.add_argument("--seed", type=int, default=0, help="scene and trajectory seed (default 0)")
    parser.add_argument("--sequences", type=int, default=4, help="number of sequences (default 4)")
    parser.add_argument("--frames", type=int, default=100, help="frames per sequence (default 100)")
    parser.add_argument("--test-sequences", type=int, default=1,
                        help="the last T sequences form the test split (default 1)")
    parser.add_argument("--width", type=int, default=341, help="image width in pixels (default 341)")
    parser.add_argument("--height", type=int, default=256, help="image height in pixels (default 256)")
    parser.add_argument("--no-depth", action="store_true", help="do not write depth images")
    parser.add_argument("--no-noise", action="store_true", help="do not add pixel noise")
    parser.add_argument("--workers", type=int, default=None,
                        help="rendering processes (default: the usable cores, or $TRANSCAMP_WORKERS)")
    parser.add_argument("--force", action="store_true",
                        help="render into an --out that holds other files (an earlier render's are removed first)")


def run(args) -> int:
    start = time.perf_counter()
    out = synthesize(args.out, seed=args.seed, num_sequences=args.sequences, frames_per_sequence=args.frames,
                     test_sequences=args.test_sequences, size=(args.width, args.height),
                     depth=not args.no_depth, noise=not args.no_noise, progress=True,
                     workers=args.workers, force=args.force)
    seconds = time.perf_counter() - start
    n = args.sequences * args.frames
    train = args.sequences - args.test_sequences
    print(f"wrote {n} frames ({train} train + {args.test_sequences} test sequences of {args.frames}, "
          f"{args.width}x{args.height}) to {out} in {seconds:.1f} s ({n / max(seconds, 1e-9):.1f} frames/s)")
    return 0
