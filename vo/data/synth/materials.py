"""Procedural surface textures and Lambertian shading of the synthetic street world.

Every surface has a material and a planar parameterisation ``(u, v)`` in metres that is an affine
function of the 3D surface point (see :mod:`vo.data.synth.world`), so the colour is a function of
the surface point alone: a point looks the same from every view, as photometric consistency
assumes. Textures are periodic tiles made of band-limited fractal noise (all scales, so image
gradients exist everywhere) plus structure (bricks, windows, slabs, panels). Each tile carries a
mip pyramid so that texture frequency is limited by the pixel footprint (mild anti-aliasing).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from vo.data.synth.appearance import (
    CLASSIC_LIBRARY_SEED,
    CLASSIC_TEXTURES,
    Appearance,
    TextureStyle,
    style_tile,
)

#: Material ids stored per triangle. ``GROUND`` is special: road, kerb, pavement and grass are
#: chosen per point from the distance to the driven path.
GROUND, BRICK, PLASTER, STONE, PANELS, CONCRETE, METAL, BARK, FOLIAGE, PAINT, GLASS, RUBBER = range(12)
ASPHALT, KERB, PAVEMENT, GRASS, CLOUDS = range(12, 17)
FACADES = (BRICK, PLASTER, STONE, PANELS)

#: Direction towards the sun in the world frame (KITTI: y down, so the sun has negative y).
LIGHT_DIR = np.array([0.45, -0.8, 0.4]) / np.linalg.norm([0.45, -0.8, 0.4])
AMBIENT, SKY_LIGHT, DIFFUSE = 0.32, 0.18, 0.62

#: Contrast of the texture noise (log-albedo std per unit); chosen so that image gradients at
#: 416 x 128 are of the order of real KITTI frames' (median |grad I| of a few grey levels per pixel).
_DETAIL = 2.2
_LIBRARY_SEED = CLASSIC_LIBRARY_SEED  # classic look: the same tiles in every world; worlds differ by layout


@dataclass(frozen=True)
class Texture:
    """A periodic RGB tile with its mip pyramid packed side by side into one atlas.

    Attributes:
        texel_m: size of one level-0 texel in metres (the tile spans ``size * texel_m``).
        atlas: float32 (S + 2, W, 3): level ``l`` (S / 2^l texels square, albedo in [0, 1]) at
            row 1 and column ``offsets[l] + 1``, with a wrapped border row/column on every side
            for bilinear lookups.
        sizes, offsets: int64 (L,) per level.
    """

    texel_m: float
    atlas: np.ndarray
    sizes: np.ndarray
    offsets: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "_sizes_f", self.sizes.astype(np.float32))
        object.__setattr__(self, "_offsets_f", (self.offsets + 0.5).astype(np.float32))

    @property
    def levels(self) -> int:
        return len(self.sizes)

    def level(self, level: int) -> np.ndarray:
        """The (S / 2^l, S / 2^l, 3) tile of one mip level."""
        size, off = int(self.sizes[level]), int(self.offsets[level]) + 1
        return self.atlas[1 : size + 1, off : off + size]

    def sample(self, u_m: np.ndarray, v_m: np.ndarray, lod: np.ndarray) -> np.ndarray:
        """Trilinear (mip-blended, wrapped) albedo (N, 3) at surface coordinates in metres.

        ``lod`` is the mip level per point (0 = full resolution; fractional levels blend).
        """
        n = len(u_m)
        if n == 0:
            return np.empty((0, 3), np.float32)
        top = self.levels - 1
        lod = np.clip(lod, 0.0, top).astype(np.float32)
        base = np.minimum(lod.astype(np.int64), top - 1)
        frac = (lod - base)[:, None]
        both = np.concatenate([base, base + 1])
        tile = np.float32(self.texel_m * self.sizes[0])
        fu = np.asarray(u_m, np.float32) / tile
        fv = np.asarray(v_m, np.float32) / tile
        fu -= np.floor(fu)
        fv -= np.floor(fv)
        size = self._sizes_f[both]
        # Level texels start one column/row into the atlas (a wrapped border on each side).
        x = np.concatenate([fu, fu]) * size + self._offsets_f[both]
        y = np.concatenate([fv, fv]) * size + np.float32(0.5)
        taps = _remap_points(self.atlas, x, y)
        a, b = taps[:n], taps[n:]
        return a + frac * (b - a)


def _remap_points(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup of (N,) pixel coordinates (cv2.remap wants maps narrower than 32767)."""
    n = len(x)
    cols = 1024
    rows = -(-n // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n], my[:n] = x, y
    out = cv2.remap(image, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * cols, -1)[:n]


def fractal_noise(size: int, rng: np.random.Generator, beta: float = 2.0, min_period: float = 2.0) -> np.ndarray:
    """Periodic float32 (size, size) noise with power spectrum ~ 1/f^beta, zero mean, unit std.

    Shaped in the Fourier domain, so it tiles seamlessly; ``min_period`` (texels) cuts the
    highest frequencies.
    """
    white = rng.standard_normal((size, size)).astype(np.float32)
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    amp = np.where(f > 0, np.maximum(f, 1.0 / size) ** (-beta / 2.0), 0.0) * (f < 1.0 / min_period)
    noise = np.fft.irfft2(np.fft.rfft2(white) * amp, s=(size, size)).astype(np.float32)
    return (noise - noise.mean()) / max(float(noise.std()), 1e-6)


def _grid(size: int, texel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Texel-centre coordinates (u, v) in metres of a tile."""
    c = (np.arange(size, dtype=np.float32) + 0.5) * texel_m
    return np.meshgrid(c, c)


def _cells(coord: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray]:
    """Integer cell index and position inside the cell (metres) of a periodic grid."""
    idx = np.floor(coord / period)
    return idx.astype(np.int64), coord - idx * period


def _hash(*ints: np.ndarray, salt: int = 0) -> np.ndarray:
    """Deterministic pseudo-random values in [0, 1) per integer cell."""
    h = np.full(np.broadcast(*ints).shape, salt * 0x9E3779B1 + 0x85EBCA6B, dtype=np.uint64)
    for k, a in enumerate(ints):
        h ^= (a.astype(np.uint64) + np.uint64(0x27D4EB2F165667C5 * (k + 1) & 0xFFFFFFFF)) * np.uint64(0x165667B1)
        h = (h ^ (h >> np.uint64(15))) * np.uint64(0x2C1B3C6D)
        h ^= h >> np.uint64(12)
    return ((h & np.uint64(0xFFFFFF)).astype(np.float32)) / np.float32(0x1000000)


def _rgb(base: tuple[float, float, float], shade: np.ndarray) -> np.ndarray:
    return np.clip(np.asarray(base, np.float32) * shade[..., None], 0.0, 1.0)


def _windows(u: np.ndarray, v: np.ndarray, wall: np.ndarray, rng: np.random.Generator,
             period_u: float, width: float, bottom: float, top: float, salt: int) -> np.ndarray:
    """Paint a grid of windows (frame, glass with per-window reflections, sill) over ``wall``.

    ``v`` is the height above the building base; the ground floor (v < 3 m) gets shop windows.
    """
    iu, fu = _cells(u, period_u)
    iv, fv = _cells(v, 3.0)
    margin = (period_u - width) / 2.0
    inside = (fu > margin) & (fu < period_u - margin) & (fv > bottom) & (fv < top)
    frame = inside & ~((fu > margin + 0.07) & (fu < period_u - margin - 0.07) & (fv > bottom + 0.07) & (fv < top - 0.07))
    mullion = inside & (np.abs(fu - period_u / 2.0) < 0.03)
    glass_level = 0.12 + 0.3 * _hash(iu, iv, salt=salt)
    streak = 0.06 * fractal_noise(u.shape[0], rng, beta=1.5)
    reflection = glass_level + 0.12 * (fv - bottom) / (top - bottom) + streak
    glass = np.stack([reflection * 0.85, reflection * 0.95, reflection * 1.1], axis=-1)
    sill = (fu > margin - 0.1) & (fu < period_u - margin + 0.1) & (fv > bottom - 0.12) & (fv <= bottom)
    out = wall.copy()
    out[inside] = glass[inside]
    out[frame | mullion] = 0.85 + 0.05 * glass[frame | mullion]
    out[sill] = 0.7 * wall[sill] + 0.2
    return out


def _brick(rng: np.random.Generator, size: int, texel: float) -> np.ndarray:
    u, v = _grid(size, texel)
    row, fv = _cells(v, 1.0 / 12.0)
    col, fu = _cells(u + 0.125 * (row % 2), 0.25)
    mortar = (fv < 0.012) | (fu < 0.012)
    tone = 0.75 + 0.35 * _hash(col, row, salt=1)
    noise = fractal_noise(size, rng, beta=1.6)
    wall = _rgb((0.62, 0.33, 0.24), tone * np.exp(_DETAIL * 0.12 * noise))
    wall[mortar] = _rgb((0.78, 0.76, 0.7), np.exp(_DETAIL * 0.08 * noise))[mortar]
    grime = np.exp(_DETAIL * 0.15 * fractal_noise(size, rng, beta=2.6))
    return _windows(u, v, wall * grime[..., None], rng, 3.0, 1.3, 0.9, 2.4, salt=2)


def _plaster(rng: np.random.Generator, size: int, texel: float) -> np.ndarray:
    u, v = _grid(size, texel)
    noise = _DETAIL * (0.1 * fractal_noise(size, rng, beta=2.2) + 0.05 * fractal_noise(size, rng, beta=1.0))
    stripe = 0.04 * np.cos(2 * np.pi * v / 3.0)
    wall = _rgb((0.86, 0.8, 0.68), np.exp(noise + stripe))
    return _windows(u, v, wall, rng, 2.4, 1.1, 0.8, 2.5, salt=3)


def _stone(rng: np.random.Generator, size: int, texel: float) -> np.ndarray:
    u, v = _grid(size, texel)
    row, fv = _cells(v, 0.5)
    col, fu = _cells(u + 0.37 * (row % 3), 1.0)
    joint = (fv < 0.02) | (fu < 0.02)
    tone = 0.85 + 0.25 * _hash(col, row, salt=4)
    noise = fractal_noise(size, rng, beta=1.8)
    wall = _rgb((0.7, 0.68, 0.62), tone * np.exp(_DETAIL * 0.12 * noise))
    wall[joint] *= 0.55
    return _windows(u, v, wall, rng, 4.0, 1.6, 0.5, 2.7, salt=5)


def _panels(rng: np.random.Generator, size: int, texel: float) -> np.ndarray:
    u, v = _grid(size, texel)
    pu, fu = _cells(u, 1.5)
    pv, fv = _cells(v, 1.5)
    seam = (fu < 0.03) | (fv < 0.03)
    tone = 0.85 + 0.2 * _hash(pu, pv, salt=6)
    stains = 0.12 * fractal_noise(size, rng, beta=2.4) + 0.06 * fractal_noise(size, rng, beta=1.2)
    wall = _rgb((0.62, 0.64, 0.66), tone * np.exp(_DETAIL * stains))
    wall[seam] *= 0.6
    strip = (np.mod(v, 3.0) > 1.0) & (np.mod(v, 3.0) < 2.2)
    glass = _rgb((0.25, 0.3, 0.36), np.exp(_DETAIL * 0.2 * fractal_noise(size, rng, beta=2.0) + 0.3 * _hash(pu, salt=7)))
    wall[strip] = glass[strip]
    return wall


def _slabs(rng: np.random.Generator, size: int, texel: float, period: float, base: tuple[float, float, float]) -> np.ndarray:
    u, v = _grid(size, texel)
    iu, fu = _cells(u, period)
    iv, fv = _cells(v, period)
    joint = (fu < 0.015) | (fv < 0.015)
    tone = 0.85 + 0.25 * _hash(iu, iv, salt=8)
    img = _rgb(base, tone * np.exp(_DETAIL * 0.12 * fractal_noise(size, rng, beta=1.4)))
    img[joint] *= 0.6
    return img


def _plain(rng: np.random.Generator, size: int, base: tuple[float, float, float], contrast: float, beta: float) -> np.ndarray:
    noise = contrast * (0.7 * fractal_noise(size, rng, beta=beta) + 0.3 * fractal_noise(size, rng, beta=1.0))
    return _rgb(base, np.exp(_DETAIL * noise))


def _bark(rng: np.random.Generator, size: int) -> np.ndarray:
    noise = fractal_noise(size, rng, beta=2.0)
    streaks = cv2.resize(fractal_noise(size // 8, rng, beta=1.2), (size, size), interpolation=cv2.INTER_CUBIC)
    streaks = cv2.resize(streaks[:, :: max(1, size // 64)], (size, size), interpolation=cv2.INTER_LINEAR)
    return _rgb((0.36, 0.27, 0.2), np.exp(_DETAIL * (0.2 * noise + 0.25 * streaks)))


def _foliage(rng: np.random.Generator, size: int) -> np.ndarray:
    leaves = fractal_noise(size, rng, beta=1.1)
    clumps = fractal_noise(size, rng, beta=2.5)
    g = np.exp(_DETAIL * (0.35 * leaves + 0.25 * clumps))
    img = _rgb((0.22, 0.4, 0.15), g)
    img[..., 0] += 0.05 * clumps
    return np.clip(img, 0.0, 1.0)


def _clouds(rng: np.random.Generator, size: int) -> np.ndarray:
    c = np.clip(0.6 * fractal_noise(size, rng, beta=3.0) + 0.15 * fractal_noise(size, rng, beta=1.6), -1.0, 1.5)
    return np.repeat(((c + 1.0) / 2.5)[..., None], 3, axis=2).astype(np.float32)


def _pyramid(tile: np.ndarray, texel_m: float) -> Texture:
    levels = [np.clip(tile, 0.0, 1.0).astype(np.float32)]
    while levels[-1].shape[0] > 4:
        prev = levels[-1]
        levels.append(cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA))
    sizes = np.array([lv.shape[0] for lv in levels], np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes + 2)[:-1]])
    atlas = np.zeros((sizes[0] + 2, int(offsets[-1] + sizes[-1] + 2), 3), np.float32)
    for lv, off in zip(levels, offsets, strict=True):
        wrapped = np.pad(lv, ((1, 1), (1, 1), (0, 0)), mode="wrap")
        atlas[: wrapped.shape[0], off : off + wrapped.shape[1]] = wrapped
    return Texture(texel_m=texel_m, atlas=atlas, sizes=sizes, offsets=offsets)


def texture_library(style: TextureStyle = CLASSIC_TEXTURES) -> dict[int, Texture]:
    """Every material's texture (built once per process and style; a few seconds of CPU).

    The textures' atlases are views into one shared array, :func:`texture_atlas`'s ``image``.
    """
    return texture_atlas(style).textures


@dataclass(frozen=True)
class TextureAtlas:
    """All material textures packed into one float32 (H, W, 3) image, for one lookup per frame.

    Per material id ``m`` (rows of the tables; ``GROUND`` has no texture and a dummy row):
    ``log2_texel[m]`` (log2 of the level-0 texel in metres), ``tile_m[m]`` (tile size, metres),
    ``top[m]`` (last mip level), ``y0[m]`` (atlas row of the texels' top edge), and per level
    ``l``: ``size[m, l]`` (texels per side) and ``x0[m, l]`` (atlas column of its left edge).
    """

    image: np.ndarray
    textures: dict[int, Texture]
    log2_texel: np.ndarray
    tile_m: np.ndarray
    top: np.ndarray
    y0: np.ndarray
    size: np.ndarray
    x0: np.ndarray

    def sample(self, material: np.ndarray, u_m: np.ndarray, v_m: np.ndarray, log2_footprint: np.ndarray) -> np.ndarray:
        """Trilinear albedo (N, 3) of textures ``material`` (N,) at surface coordinates in metres.

        ``log2_footprint`` is log2 of the pixel footprint in metres; the mip level is that minus
        ``log2_texel`` (the same lookup as :meth:`Texture.sample`, for mixed materials at once).
        """
        n = len(material)
        if n == 0:
            return np.empty((0, 3), np.float32)
        top = self.top[material]
        lod = np.clip(log2_footprint - self.log2_texel[material], np.float32(0.0), top.astype(np.float32))
        base = np.minimum(lod.astype(np.int64), top - 1)
        frac = (lod - base.astype(np.float32))[:, None]
        tile = self.tile_m[material]
        fu = u_m / tile
        fv = v_m / tile
        fu -= np.floor(fu)
        fv -= np.floor(fv)
        k = material.astype(np.int64) * self.size.shape[1] + base
        y0 = self.y0[material]
        # Both levels' tap coordinates go into one padded map (cv2.remap wants maps narrower than 32767).
        cols = 1024
        rows = -(-2 * n // cols)
        mx = np.zeros(rows * cols, np.float32)
        my = np.zeros(rows * cols, np.float32)
        for half, level in ((slice(0, n), k), (slice(n, 2 * n), k + 1)):
            size = self.size.reshape(-1)[level]
            np.multiply(fu, size, out=mx[half])
            mx[half] += self.x0.reshape(-1)[level]
            np.multiply(fv, size, out=my[half])
            my[half] += y0
        taps = cv2.remap(self.image, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).reshape(rows * cols, 3)
        a, b = taps[:n], taps[n : 2 * n]
        out = b - a
        out *= frac
        out += a
        return out


@functools.lru_cache(maxsize=2)
def texture_atlas(style: TextureStyle = CLASSIC_TEXTURES) -> TextureAtlas:
    """The texture library of a style packed into one atlas (shelf packing, largest first; built
    once per process and style, the last two kept)."""
    separate = _build_library(style)
    ids = sorted(separate, key=lambda m: (-separate[m].atlas.shape[0], m))
    width = max(t.atlas.shape[1] for t in separate.values())
    places: dict[int, tuple[int, int]] = {}
    x = y = shelf = 0
    for m in ids:
        h, w = separate[m].atlas.shape[:2]
        if x + w > width:
            x, y, shelf = 0, y + shelf, 0
        places[m] = (y, x)
        x, shelf = x + w, max(shelf, h)
    image = np.zeros((y + shelf, width, 3), np.float32)
    rows = max(separate) + 1
    levels = max(t.levels for t in separate.values())
    log2_texel, tile_m = np.zeros(rows, np.float32), np.ones(rows, np.float32)
    top, y0 = np.ones(rows, np.int64), np.zeros(rows, np.float32)
    size, x0 = np.ones((rows, levels + 1), np.float32), np.zeros((rows, levels + 1), np.float32)
    textures = {}
    for m, tex in separate.items():
        (r, c), (h, w) = places[m], tex.atlas.shape[:2]
        image[r : r + h, c : c + w] = tex.atlas
        textures[m] = Texture(tex.texel_m, image[r : r + h, c : c + w], tex.sizes, tex.offsets)
        log2_texel[m] = np.log2(tex.texel_m)
        tile_m[m] = tex.texel_m * tex.sizes[0]
        top[m] = tex.levels - 1
        y0[m] = r + 0.5  # level texels start one row into their block (wrapped border)
        size[m, : tex.levels] = tex.sizes
        x0[m, : tex.levels] = c + tex.offsets + 0.5
    return TextureAtlas(image, textures, log2_texel, tile_m, top, y0, size, x0)


def _build_library(style: TextureStyle) -> dict[int, Texture]:
    """The tiles of every material; a non-classic style changes the noise seed, the texel scale
    (whole patterns grow or shrink, so tiles stay seamless), the contrast and the colours."""
    rng = np.random.default_rng(style.seed)
    big, small = 1024, 512
    facade_texel = 12.0 / big  # 12 m tiles: whole numbers of windows, bricks and floors
    tiles = {
        BRICK: (_brick(rng, big, facade_texel), facade_texel),
        PLASTER: (_plaster(rng, big, facade_texel), facade_texel),
        STONE: (_stone(rng, big, facade_texel), facade_texel),
        PANELS: (_panels(rng, big, facade_texel), facade_texel),
        CONCRETE: (_slabs(rng, small, 8.0 / small, 2.0, (0.6, 0.6, 0.58)), 8.0 / small),
        METAL: (_plain(rng, small, (0.5, 0.52, 0.55), 0.15, 1.6), 2.0 / small),
        BARK: (_bark(rng, small), 2.0 / small),
        FOLIAGE: (_foliage(rng, small), 3.0 / small),
        PAINT: (_plain(rng, small, (0.8, 0.8, 0.8), 0.08, 2.2), 4.0 / small),
        GLASS: (_plain(rng, small, (0.16, 0.19, 0.23), 0.35, 2.6), 4.0 / small),
        RUBBER: (_plain(rng, small // 2, (0.1, 0.1, 0.1), 0.3, 1.2), 1.0 / small),
        ASPHALT: (_plain(rng, big, (0.33, 0.33, 0.34), 0.3, 1.3), 8.0 / big),
        KERB: (_slabs(rng, small, 4.0 / small, 1.0, (0.72, 0.72, 0.7)), 4.0 / small),
        PAVEMENT: (_slabs(rng, small, 6.0 / small, 0.5, (0.62, 0.58, 0.55)), 6.0 / small),
        GRASS: (_plain(rng, small, (0.3, 0.42, 0.18), 0.3, 1.5), 6.0 / small),
        CLOUDS: (_clouds(rng, small), 1.0 / small),
    }
    if style.classic:
        return {m: _pyramid(tile, texel) for m, (tile, texel) in tiles.items()}
    return {m: _pyramid(tile if m == CLOUDS else style_tile(tile, style, m), texel * style.scale)
            for m, (tile, texel) in tiles.items()}


def shading(normals: np.ndarray, lit: np.ndarray, n_dot_l: np.ndarray | None = None,
            look: Appearance | None = None) -> np.ndarray:
    """Lambertian irradiance factor (N,) float32 for world normals (N, 3); ``lit`` False where in shadow.

    Ambient + a sky term for upward-facing surfaces + the sun's ``max(0, n . l)`` (``n_dot_l``
    (N,) may be passed when already computed); ``look`` gives the sun and the coefficients
    (default: the classic look's).
    """
    normals = np.asarray(normals, np.float32)
    ambient, sky_light, diffuse = (AMBIENT, SKY_LIGHT, DIFFUSE) if look is None else (look.ambient, look.sky_light, look.diffuse)
    if n_dot_l is None:
        light = LIGHT_DIR if look is None else look.sun_direction
        n_dot_l = normals @ light.astype(np.float32)
    sun = np.maximum(n_dot_l, np.float32(0.0)) * lit
    up = np.maximum(-normals[:, 1], np.float32(0.0))
    return (np.float32(ambient) + np.float32(sky_light) * up + np.float32(diffuse) * sun).astype(np.float32)


def sky_colour(directions: np.ndarray, look: Appearance | None = None) -> np.ndarray:
    """Sky radiance (N, 3) for world ray directions (N, 3): a vertical gradient plus clouds.

    Depends on the direction only (the sky is at infinity), so it is consistent across views;
    ``look`` gives its colours, cloud cover and cloud texture (default: the classic look's).
    """
    look = Appearance() if look is None else look
    d = directions / np.sqrt(np.einsum("ij,ij->i", directions, directions))[:, None]
    elevation = np.arcsin(np.clip(-d[:, 1], -1.0, 1.0))
    t = np.clip(elevation / 0.6, 0.0, 1.0)[:, None]
    horizon = np.array(look.horizon, np.float32)
    zenith = np.array(look.zenith, np.float32)
    base = horizon + (zenith - horizon) * t
    azimuth = np.arctan2(d[:, 0], d[:, 2])
    clouds = texture_library(look.textures)[CLOUDS]
    c = clouds.sample(azimuth / (2 * np.pi), np.clip(elevation, 0.0, None) * 0.6, np.full(len(d), 2.0))[:, :1]
    cover = np.clip(c - look.cloud_threshold, 0.0, 1.0) * 1.6 * np.clip(elevation[:, None] * 8.0, 0.0, 1.0)
    return (base + (0.97 - base) * cover).astype(np.float32)
