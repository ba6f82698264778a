"""Simulated scenes and simulator optics, in physical units.

Coordinates (camera space, millimetres): the lens centre is the origin, ``z`` is the depth in
front of the lens, ``X`` points right and ``Y`` down as seen in the (upright) image.

A :class:`Scene` is a list of textured planar :class:`Surface` objects with alpha masks, ordered
front to back; the last one is usually a far background whose texture repeats (mirrors) so it
fills every field of view. Surfaces must not interpenetrate where they overlap in the view: the
renderer composites them in this fixed order.

Named scenes: :data:`SCENES` (name -> description) and :func:`make_scene`. They are designed for
the ``dslr`` preset's field of view (28 mm lens on a 22.3 mm wide sensor, about 43 x 29 degrees)
and are independent of image size.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
from dataclasses import dataclass

import cv2
import numpy as np

from focusd.drivers.sim import textures as tx

BORDERS = ("transparent", "mirror")


@dataclass(frozen=True)
class SimOptics:
    """Optics of the simulated camera.

    Lengths in mm, image size in pixels, lens range in dioptres (``lens_min_dpt`` is the far
    end, 0 = infinity; ``lens_max_dpt`` the nearest focus).
    """

    focal_length_mm: float
    f_number: float
    pixel_pitch_mm: float
    width: int
    height: int
    lens_min_dpt: float = 0.0
    lens_max_dpt: float = 2.5
    model: str = "focusd-sim"

    def __post_init__(self):
        for name in ("focal_length_mm", "f_number", "pixel_pitch_mm", "lens_min_dpt", "lens_max_dpt"):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and math.isfinite(value)):
                raise ValueError(f"SimOptics.{name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))  # plain floats: JSON-ready
        for name in ("focal_length_mm", "f_number", "pixel_pitch_mm"):
            if getattr(self, name) <= 0:
                raise ValueError(f"SimOptics.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Integral) and value >= 8):
                raise ValueError(f"SimOptics.{name} must be an integer >= 8 pixels, got {value!r}")
            object.__setattr__(self, name, int(value))
        if not 0 <= self.lens_min_dpt < self.lens_max_dpt < 1000.0 / self.focal_length_mm:
            raise ValueError(
                f"SimOptics lens range {self.lens_min_dpt}..{self.lens_max_dpt} dpt must satisfy "
                f"0 <= min < max < 1000/focal_length_mm"
            )

    PRESETS = ("dslr", "picam3")

    @classmethod
    def preset(cls, name: str = "dslr", *, width: int = 960, height: int = 640) -> SimOptics:
        """A named camera with square pixels, scaled so the sensor width is preserved.

        * ``dslr``: the paper's Canon 7D with a 28 mm f/4.5 lens, 22.3 mm wide sensor,
          lens range 0..2.5 dpt (40 cm to infinity).
        * ``picam3``: Raspberry Pi Camera Module 3, 4.74 mm f/1.8, 6.45 mm wide sensor
          (4608 px at 1.4 um), lens range 0..10 dpt (10 cm to infinity).
        """
        if name == "dslr":
            return cls(28.0, 4.5, 22.3 / width, width, height, 0.0, 2.5, "sim-canon-7d-28mm")
        if name == "picam3":
            return cls(4.74, 1.8, 6.45 / width, width, height, 0.0, 10.0, "sim-picam3")
        raise ValueError(f"camera preset {name!r} is unknown; choose one of {list(cls.PRESETS)}")

    def aperture_radius_mm(self, f_number: float | None = None) -> float:
        """A = f / (2 N)."""
        return self.focal_length_mm / (2.0 * (f_number or self.f_number))

    def sensor_distance_mm(self, lens_position_dpt: float) -> float:
        """Thin lens: S = 1 / (1/f - P/1000)."""
        denom = 1.0 / self.focal_length_mm - lens_position_dpt / 1000.0
        if denom <= 0:
            raise ValueError(
                f"lens_position_dpt={lens_position_dpt} focuses closer than the focal length "
                f"({self.focal_length_mm} mm); it must be < {1000.0 / self.focal_length_mm:.1f}"
            )
        return 1.0 / denom

    def blur_radius_px(self, object_dpt, lens_position_dpt: float, f_number: float | None = None):
        """Signed defocus radius in pixels, C = A S (P_hat - P) / 1000 / pitch (paper Eq. 1)."""
        s = self.sensor_distance_mm(lens_position_dpt)
        a = self.aperture_radius_mm(f_number)
        return a * s * (np.asarray(object_dpt, np.float64) - lens_position_dpt) / 1000.0 / self.pixel_pitch_mm

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class TextureLevel:
    """One prefiltered level of a surface's premultiplied RGBA texture.

    ``image`` is ``(h, w, 4)`` float32; a point at base-texel coordinate ``b`` (texel centres at
    integers) is at ``b * scale + offset`` in this level. ``sigma`` is the Gaussian width of the
    level in base texels.
    """

    image: np.ndarray
    scale: float
    offset: float
    sigma: float


# Level l has Gaussian sigma 0.5 * 2**(l/2) base texels (half-octave steps); level 0 is the
# unfiltered texture, whose bilinear interpolation counts as sigma 0.5.
LEVEL0_SIGMA = 0.5


def level_sigma(index: float) -> float:
    return LEVEL0_SIGMA * 2.0 ** (index / 2.0)


@dataclass(frozen=True, eq=False)
class Surface:
    """A textured plane ``z = z0_mm + slope[0] * X + slope[1] * Y`` (mm) with an alpha mask.

    The texture covers the lateral rectangle of size ``size_mm = (width, height)`` centred on
    ``centre_mm = (X, Y)``; texture columns run along X, rows along Y. (For a tilted plane the
    texture is mapped by lateral position, so it is stretched along the slope.)

    ``texture`` is ``(H, W, 3)`` float32 linear radiance (not premultiplied), ``alpha`` ``(H, W)``
    float32 in 0..1. ``border`` is ``"transparent"`` (nothing outside the rectangle) or
    ``"mirror"`` (the texture repeats mirrored, for backgrounds that must fill the view).
    """

    name: str
    texture: np.ndarray
    alpha: np.ndarray
    z0_mm: float
    centre_mm: tuple[float, float] = (0.0, 0.0)
    size_mm: tuple[float, float] = (1000.0, 1000.0)
    slope: tuple[float, float] = (0.0, 0.0)
    border: str = "transparent"

    def __post_init__(self):
        tex = np.asarray(self.texture, np.float32)
        alpha = np.asarray(self.alpha, np.float32)
        if tex.ndim != 3 or tex.shape[2] != 3:
            raise ValueError(f"surface {self.name!r}: texture must be (H, W, 3), got {tex.shape}")
        if alpha.shape != tex.shape[:2]:
            raise ValueError(
                f"surface {self.name!r}: alpha shape {alpha.shape} must equal texture shape {tex.shape[:2]}"
            )
        if not (np.isfinite(tex).all() and (tex >= 0).all()):
            raise ValueError(f"surface {self.name!r}: texture must be finite and >= 0")
        if not ((alpha >= 0).all() and (alpha <= 1).all()):
            raise ValueError(f"surface {self.name!r}: alpha must lie in 0..1")
        if self.border not in BORDERS:
            raise ValueError(f"surface {self.name!r}: border must be one of {BORDERS}, got {self.border!r}")
        if min(self.size_mm) <= 0:
            raise ValueError(f"surface {self.name!r}: size_mm must be > 0, got {self.size_mm}")
        if self.border == "mirror" and any(self.slope):
            raise ValueError(f"surface {self.name!r}: a mirrored (infinite) surface must be fronto-parallel")
        lo, hi = self.depth_range_mm()
        if lo <= 0 or not math.isfinite(hi):
            raise ValueError(f"surface {self.name!r}: its depth must be > 0 mm everywhere, got {lo:.1f}..{hi:.1f}")
        # Private read-only copies: scenes are cached and shared (see make_scene).
        tex, alpha = np.array(tex, order="C"), np.array(alpha, order="C")
        tex.flags.writeable = alpha.flags.writeable = False
        object.__setattr__(self, "texture", tex)
        object.__setattr__(self, "alpha", alpha)

    @property
    def tilted(self) -> bool:
        return bool(self.slope[0] or self.slope[1])

    @property
    def texel_mm(self) -> tuple[float, float]:
        h, w = self.alpha.shape
        return self.size_mm[0] / w, self.size_mm[1] / h

    @property
    def top_left_mm(self) -> tuple[float, float]:
        return self.centre_mm[0] - self.size_mm[0] / 2, self.centre_mm[1] - self.size_mm[1] / 2

    def depth_at(self, x_mm, y_mm):
        """Depth z (mm) of the plane at lateral position (X, Y)."""
        return self.z0_mm + self.slope[0] * np.asarray(x_mm) + self.slope[1] * np.asarray(y_mm)

    def depth_range_mm(self) -> tuple[float, float]:
        """Nearest and farthest depth over the texture rectangle."""
        x0, y0 = self.top_left_mm
        xs = np.array([x0, x0 + self.size_mm[0]])
        ys = np.array([y0, y0 + self.size_mm[1]])
        z = self.depth_at(xs[:, None], ys[None, :])
        return float(z.min()), float(z.max())

    @functools.cached_property
    def levels(self) -> tuple[TextureLevel, ...]:
        """Gaussian-prefiltered premultiplied RGBA levels (built on first use, then cached)."""
        return _build_levels(self.texture, self.alpha, mirror=self.border == "mirror")


def _build_levels(texture: np.ndarray, alpha: np.ndarray, *, mirror: bool) -> tuple[TextureLevel, ...]:
    # Each level is blurred incrementally from the previous one and halved in size whenever its
    # blur spans >= 2 of its own texels, so building all of them costs about one full-size blur.
    rgba = np.concatenate([texture * alpha[:, :, None], alpha[:, :, None]], axis=2).astype(np.float32)
    border = cv2.BORDER_REFLECT_101 if mirror else cv2.BORDER_CONSTANT
    levels = [TextureLevel(rgba, 1.0, 0.0, LEVEL0_SIGMA)]
    image, scale, offset, sigma = rgba, 1.0, 0.0, LEVEL0_SIGMA
    size = max(texture.shape[:2])
    index = 0
    while True:
        index += 1
        target = level_sigma(index)
        # A mirrored texture blurred beyond its size is flat; a transparent one keeps spreading
        # (a small sprite seen through a wide aperture), so its pyramid goes further.
        if mirror and (target > 2.0 * size or min(image.shape[:2]) < 4):
            break
        if not mirror and target > 64.0 * size:
            break
        inc = math.sqrt(target**2 - sigma**2) * scale  # in this level's texels
        if not mirror:
            pad = int(math.ceil(3.0 * inc)) + 1
            image = cv2.copyMakeBorder(image, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
            offset += pad
        image = cv2.GaussianBlur(image, (0, 0), inc, borderType=border)
        sigma = target
        if sigma * scale >= 2.0 and min(image.shape[:2]) >= 8:
            h, w = image.shape[:2]
            if h % 2 or w % 2:  # an odd edge row or column would be dropped (and its light lost)
                image = cv2.copyMakeBorder(image, 0, h % 2, 0, w % 2, border, value=0)
                h, w = image.shape[:2]
            image = cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
            # The 2x2 box adds a variance of 1/4 old texel^2; count it so errors do not pile up.
            sigma = math.sqrt(sigma**2 + 0.25 / scale**2)
            # INTER_AREA: new texel j averages old texels 2j and 2j+1, centred at old 2j + 0.5.
            scale, offset = scale / 2.0, (offset - 0.5) / 2.0
        levels.append(TextureLevel(np.ascontiguousarray(image), scale, offset, sigma))
    for level in levels:
        level.image.flags.writeable = False
    return tuple(levels)


@dataclass(frozen=True, eq=False)
class Scene:
    """Surfaces ordered front to back (by depth at their centres) plus a name and description."""

    name: str
    surfaces: tuple[Surface, ...]
    description: str = ""

    def __post_init__(self):
        if not self.surfaces:
            raise ValueError(f"scene {self.name!r} has no surfaces")
        ordered = sorted(self.surfaces, key=lambda s: s.depth_at(*s.centre_mm))
        object.__setattr__(self, "surfaces", tuple(ordered))

    def depth_range_dpt(self) -> tuple[float, float]:
        """(farthest, nearest) surface depth in dioptres."""
        lo = min(s.depth_range_mm()[0] for s in self.surfaces)
        hi = max(s.depth_range_mm()[1] for s in self.surfaces)
        return 1000.0 / hi, 1000.0 / lo


# ---------------------------------------------------------------------------------------
# Named scenes (designed for the dslr field of view: tan(half angle) 0.40 across, 0.27 down)


def _card(name, texture, alpha, z, centre, width, *, slope=(0.0, 0.0), border="transparent") -> Surface:
    h, w = alpha.shape
    return Surface(name, texture, alpha, float(z), tuple(map(float, centre)), (float(width), float(width) * h / w), slope, border)


def _fit(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    return np.clip(cv2.resize(mask, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR), 0.0, 1.0)


def _background(texture: np.ndarray, z: float, width: float, name: str = "background") -> Surface:
    return _card(name, texture, tx.full_mask(texture.shape[:2]), z, (0.0, 0.0), width, border="mirror")


def _scene_occluder(seed: int) -> list[Surface]:
    # A background with sharp detail everywhere: the coffee photograph has its own bokeh, which
    # no focus measure can place (depth RMSE 2.6 vs 1.4 slice spacings at 480x320x12).
    back = _background(tx.photo("chelsea", seed=seed), 2000.0, 2000.0)
    tex = tx.photo("rocket", seed=seed + 1)  # blue sky and steel: unlike the fur behind
    horse = _fit(tx.silhouette_mask("horse"), (tex.shape[0] * 328 // 400, tex.shape[1]))
    tex = cv2.resize(tex, (horse.shape[1], horse.shape[0]), interpolation=cv2.INTER_AREA)
    front = _card("occluder", tex, horse, 450.0, (-40.0, 10.0), 260.0)
    return [front, back]


def _scene_tilted(seed: int) -> list[Surface]:
    back = _background(tx.photo("grass", tint=(0.5, 0.9, 0.4), seed=seed), 4000.0, 4000.0)
    gravel = tx.photo("gravel", tint=(1.0, 0.8, 0.6), seed=seed + 1)
    # z = 750 + 1.256 X: 0.5 m at the left edge of the view, 1.5 m at the right edge.
    ramp = Surface(
        "ramp", gravel, tx.full_mask(gravel.shape[:2]), 750.0, (225.0, 0.0), (1050.0, 1000.0), (1.256, 0.0)
    )
    return [ramp, back]


def _scene_layers(seed: int) -> list[Surface]:
    back = _background(tx.photo("grass", tint=(0.6, 0.8, 0.5), seed=seed), 3500.0, 3500.0)
    rocket = tx.photo("rocket", seed=seed + 1)
    far = _card("far", rocket, tx.rounded_rect_mask(rocket.shape[:2]), 1600.0, (280.0, -60.0), 700.0)
    cat = tx.photo("chelsea", seed=seed + 2)
    mid = _card("middle", cat, tx.ellipse_mask(cat.shape[:2]), 1000.0, (-20.0, 70.0), 420.0)
    cup = tx.photo("coffee", seed=seed + 3)
    near = _card("near", cup, tx.rounded_rect_mask(cup.shape[:2]), 600.0, (-120.0, -30.0), 190.0)
    return [near, mid, far, back]


def _scene_textureless(seed: int) -> list[Surface]:
    back = _background(tx.photo("brick", tint=(0.9, 0.6, 0.5), seed=seed), 2500.0, 2500.0)
    wall = _card("wall", tx.flat((400, 500), (0.35, 0.33, 0.3)), tx.full_mask((400, 500)), 1200.0, (0.0, 0.0), 520.0)
    face = tx.photo("astronaut", seed=seed + 1)
    disc = _card("disc", face, tx.ellipse_mask(face.shape[:2]), 800.0, (-170.0, 40.0), 160.0)
    rocket = tx.photo("rocket", seed=seed + 2)
    card = _card("card", rocket, tx.rounded_rect_mask(rocket.shape[:2]), 800.0, (200.0, -60.0), 180.0)
    return [disc, card, wall, back]


def point_lights(name: str, z_mm: float, centres_mm, *, radius_mm: float, radiance, colour=(1.0, 1.0, 1.0)) -> list[Surface]:
    """Emissive discs at depth ``z_mm``, one small surface each (so each costs only its own
    few pixels to render). ``centres_mm`` is ``(n, 2)`` lateral (X, Y); ``radiance`` scalar or
    ``(n,)`` linear radiance (well above 1 saturates)."""
    centres = np.asarray(centres_mm, np.float64).reshape(-1, 2)
    radiances = np.broadcast_to(np.asarray(radiance, np.float64), (len(centres),))
    size = (4.0 * radius_mm, 4.0 * radius_mm)
    out = []
    for i, ((x, y), rad) in enumerate(zip(centres, radiances, strict=True)):
        tex, alpha = tx.emissive_discs((32, 32), size, [(0.0, 0.0)], radius_mm=radius_mm, radiance=rad, colour=colour)
        out.append(Surface(f"{name}-{i}", tex, alpha, float(z_mm), (float(x), float(y)), size))
    return out


def _scene_highlights(seed: int) -> list[Surface]:
    rng = np.random.default_rng(seed)
    back = _background(tx.photo("hubble", tint=(0.5, 0.5, 0.5), seed=seed), 3000.0, 3000.0)
    lights = []
    for name, z, count, radius in (("light-far", 1500.0, 14, 4.0), ("light-near", 700.0, 6, 2.0)):
        half_w, half_h = 0.40 * z, 0.27 * z
        centres = np.stack([rng.uniform(-half_w, half_w, count), rng.uniform(-half_h, half_h, count)], 1)
        radiance = rng.uniform(5.0, 50.0, count)
        lights += point_lights(name, z, centres, radius_mm=radius, radiance=radiance, colour=(1.0, 0.85, 0.6))
    cat = tx.photo("chelsea", seed=seed + 1)
    obj = _card("cat", cat, tx.rounded_rect_mask(cat.shape[:2]), 900.0, (-120.0, 40.0), 300.0)
    return [*lights, obj, back]


def _scene_macro(seed: int) -> list[Surface]:
    # For close-focusing cameras (picam3: 10 cm): a small flower-like disc at 12 cm over a
    # textured card at 30 cm; at f/1.8 the background blur spans tens of pixels.
    back = _background(tx.photo("coffee", tint=(0.9, 0.8, 0.7), seed=seed), 300.0, 600.0)
    face = tx.photo("astronaut", seed=seed + 1)
    subject = _card("subject", face, tx.ellipse_mask(face.shape[:2]), 120.0, (-15.0, 5.0), 70.0)
    return [subject, back]


_BUILDERS = {
    "occluder": (_scene_occluder, "horse-shaped textured occluder at 0.45 m over a textured wall (a cat photograph) at 2 m (the halo case)"),
    "tilted": (_scene_tilted, "textured plane tilted left-to-right from 0.5 m to 1.5 m (a depth ramp)"),
    "layers": (_scene_layers, "three textured cut-outs at 0.6, 1.0 and 1.6 m over a background at 3.5 m"),
    "textureless": (_scene_textureless, "flat textureless wall at 1.2 m between textured cut-outs at 0.8 m and a brick wall at 2.5 m"),
    "macro": (_scene_macro, "close-up: a textured disc at 12 cm over a card at 30 cm (needs a lens that focuses to 10 cm, e.g. picam3)"),
    "highlights": (_scene_highlights, "emissive point lights (radiance 5-50, they saturate) at 0.7 and 1.5 m, a cut-out at 0.9 m, background at 3 m"),
}

SCENES: dict[str, str] = {name: desc for name, (_, desc) in _BUILDERS.items()}


def make_scene(name: str, *, seed: int = 0) -> Scene:
    """A named scene (see :data:`SCENES`). ``seed`` varies texture grain and light placement.

    Scenes are cached per (name, seed) and shared, with their prefiltered texture pyramids
    (building one takes about a second); their arrays are read-only.
    """
    if name not in _BUILDERS:
        raise ValueError(f"scene {name!r} is unknown; choose one of: {', '.join(SCENES)}")
    return _cached_scene(name, int(seed))


@functools.lru_cache(maxsize=8)
def _cached_scene(name: str, seed: int) -> Scene:
    builder, description = _BUILDERS[name]
    return Scene(name, tuple(builder(seed)), description)
