"""How a synthetic world looks, apart from its geometry: textures, light, sky and camera.

The ``classic`` look is the one every world had before looks existed (one texture library, one
sun, one sky, an ideal camera); evaluation worlds 00-09 and the tests keep it. A ``varied`` look
draws, per world, everything a renderer or a real camera would change, so that a network trained
on many worlds learns geometry rather than one renderer's textures (issue 13):

- textures: another realisation of the library's noise (its seed), another texel scale, another
  contrast and a per-material colour shift (hue, saturation, brightness);
- light: the sun's direction (azimuth, 25-75 degrees elevation) and strength, ambient and sky light
  (from hard sun to overcast);
- sky: horizon and zenith colours and cloud cover;
- camera: white balance, gain and gamma, vignetting, optical blur and per-frame sensor noise.

Everything but the noise is a property of the world, so a surface point still looks the same from
every view (up to vignetting and noise, as on a real camera).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

LOOKS = ("classic", "varied")
#: The classic look's texture library seed, sun and light coefficients.
CLASSIC_LIBRARY_SEED = 20180618
CLASSIC_SUN = (0.45, -0.8, 0.4)
CLASSIC_LIGHT = (0.32, 0.18, 0.62)  # ambient, sky light (upward surfaces), sun (diffuse)
CLASSIC_HORIZON = (0.86, 0.88, 0.9)
CLASSIC_ZENITH = (0.38, 0.56, 0.85)
CLASSIC_CLOUD_THRESHOLD = 0.35


@dataclasses.dataclass(frozen=True)
class TextureStyle:
    """What changes the texture library (hashable: it keys the library cache)."""

    seed: int = CLASSIC_LIBRARY_SEED
    scale: float = 1.0  # texel size multiplier (all materials)
    contrast: float = 1.0  # exponent on each tile's albedo relative to its mean (1 = as built)
    colour_shift: tuple[tuple[float, float, float], ...] = ()  # per material: (hue turn in [-0.5, 0.5], saturation x, brightness x)

    @property
    def classic(self) -> bool:
        return self == TextureStyle()


#: The classic look's textures (the library every world had before looks existed).
CLASSIC_TEXTURES = TextureStyle()


@dataclasses.dataclass(frozen=True)
class Appearance:
    """Everything about a world's look that is not geometry; ``Appearance()`` is the classic look."""

    textures: TextureStyle = TextureStyle()
    sun: tuple[float, float, float] = CLASSIC_SUN  # direction towards the sun, world frame (y down)
    ambient: float = CLASSIC_LIGHT[0]
    sky_light: float = CLASSIC_LIGHT[1]
    diffuse: float = CLASSIC_LIGHT[2]
    horizon: tuple[float, float, float] = CLASSIC_HORIZON
    zenith: tuple[float, float, float] = CLASSIC_ZENITH
    cloud_threshold: float = CLASSIC_CLOUD_THRESHOLD  # lower: more cloud
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gain: float = 1.0
    gamma: float = 1.0  # applied to the normalised image (1 = linear)
    vignetting: float = 0.0  # relative darkening at the image corners
    blur_px: float = 0.0  # Gaussian sigma of the optics, in pixels at 416 px width
    noise: float = 0.0  # sensor noise std in grey levels (0-255)

    @property
    def camera_is_ideal(self) -> bool:
        return (self.white_balance, self.gain, self.gamma, self.vignetting, self.blur_px, self.noise) == (
            (1.0, 1.0, 1.0), 1.0, 1.0, 0.0, 0.0, 0.0)

    @property
    def sun_direction(self) -> np.ndarray:
        d = np.asarray(self.sun, np.float64)
        return d / np.linalg.norm(d)

    @property
    def sun_elevation_deg(self) -> float:
        return float(np.degrees(np.arcsin(-self.sun_direction[1])))

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def sample_appearance(rng: np.random.Generator, materials: int) -> Appearance:
    """A random look (the ranges span sunny to overcast scenes and clean to cheap cameras).

    ``materials`` is the number of material ids that get a colour shift.
    """
    shifts = tuple((float(rng.uniform(-0.08, 0.08)), float(rng.uniform(0.5, 1.5)), float(np.exp(rng.normal(0.0, 0.2))))
                   for _ in range(materials))
    textures = TextureStyle(seed=int(rng.integers(1, 2**31 - 1)), scale=float(np.exp(rng.uniform(np.log(0.6), np.log(1.6)))),
                            contrast=float(rng.uniform(0.6, 1.5)), colour_shift=shifts)
    azimuth = rng.uniform(0.0, 2.0 * np.pi)
    elevation = np.radians(rng.uniform(25.0, 75.0))
    sun = (float(np.cos(elevation) * np.sin(azimuth)), float(-np.sin(elevation)), float(np.cos(elevation) * np.cos(azimuth)))
    overcast = float(rng.uniform(0.0, 1.0))  # 0 hard sun, 1 overcast
    diffuse = 0.75 - 0.55 * overcast
    ambient = 0.22 + 0.25 * overcast
    grey_sky = overcast * 0.8
    zenith = np.array(CLASSIC_ZENITH) * (1 - grey_sky) + 0.75 * grey_sky + rng.normal(0.0, 0.04, 3)
    horizon = np.array(CLASSIC_HORIZON) + rng.normal(0.0, 0.04, 3)
    return Appearance(
        textures=textures, sun=sun, ambient=ambient, sky_light=float(rng.uniform(0.08, 0.25)), diffuse=diffuse,
        horizon=tuple(float(x) for x in np.clip(horizon, 0.3, 1.0)),
        zenith=tuple(float(x) for x in np.clip(zenith, 0.2, 1.0)),
        cloud_threshold=float(rng.uniform(0.1, 0.6)),
        white_balance=tuple(float(x) for x in np.exp(rng.normal(0.0, 0.06, 3))),
        gain=float(np.exp(rng.uniform(np.log(0.7), np.log(1.35)))), gamma=float(rng.uniform(0.8, 1.25)),
        vignetting=float(rng.uniform(0.0, 0.35)), blur_px=float(rng.uniform(0.0, 0.9)),
        noise=float(rng.uniform(0.0, 3.0)),
    )


def style_tile(tile: np.ndarray, style: TextureStyle, material: int) -> np.ndarray:
    """A texture tile (H, W, 3, albedo in [0, 1]) with the style's contrast and colour shift."""
    if style.contrast != 1.0:
        mean = np.maximum(tile.reshape(-1, 3).mean(axis=0), 1e-3)
        tile = mean * np.power(np.maximum(tile / mean, 1e-4), style.contrast)
    if material < len(style.colour_shift):
        hue, saturation, brightness = style.colour_shift[material]
        hsv = cv2.cvtColor(np.clip(tile, 0.0, 1.0).astype(np.float32), cv2.COLOR_RGB2HSV)
        hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * hue, 360.0)
        hsv[..., 1] = np.clip(hsv[..., 1] * saturation, 0.0, 1.0)
        hsv[..., 2] = hsv[..., 2] * brightness
        tile = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return np.clip(tile, 0.0, 1.0).astype(np.float32)


def apply_camera(colour: np.ndarray, look: Appearance, rng: np.random.Generator | None) -> np.ndarray:
    """The camera's response to (K, H, W, 3) radiance in grey levels: white balance and gain,
    gamma, vignetting, optical blur, then sensor noise (``rng``: the frame's own stream)."""
    k, h, w, _ = colour.shape
    out = colour * (np.asarray(look.white_balance, np.float32) * np.float32(look.gain))
    if look.gamma != 1.0:
        out = np.float32(255.0) * np.power(np.clip(out / np.float32(255.0), 0.0, None), np.float32(1.0 / look.gamma))
    if look.vignetting > 0.0:
        y, x = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((x - (w - 1) / 2) / (w / 2)) ** 2 + ((y - (h - 1) / 2) / (w / 2)) ** 2
        corner = ((w / 2) ** 2 + (h / 2) ** 2) / (w / 2) ** 2
        out = out * (1.0 - np.float32(look.vignetting) * r2 / np.float32(corner))[None, :, :, None]
    if look.blur_px > 0.0:
        sigma = look.blur_px * w / 416.0
        out = np.stack([cv2.GaussianBlur(np.ascontiguousarray(img, np.float32), (0, 0), sigma) for img in out])
    if look.noise > 0.0 and rng is not None:
        out = out + rng.normal(0.0, look.noise, out.shape).astype(np.float32)
    return out.astype(np.float32)
