"""Surface textures for the simulator: photographs, procedural patterns and the user's own images.

Every texture is a tileable ``(h, w, 3)`` float32 array of *linear* RGB reflectance in [0, 1]
(photographs are sRGB-decoded). A :class:`TextureSpec` names a texture and how it sits on a
surface (``span_m``: the physical width of one tile, rotation, offset, gain, contrast); it is
plain data, so scenes serialise to JSON and re-render identically. :class:`TextureLibrary`
turns specs into torch tensors (cached) and samples them bilinearly with wrap-around.

Spatial frequency matters: on the sensor a surface at virtual depth ``v`` is demagnified, and the
pipeline expects the detail of real scenes, a few natural-frame pixels. Scene sampling therefore
sets ``span_m`` so that one texel covers 1-4 natural-frame pixels at the surface's depth.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from scipy import ndimage

from ..colour import srgb_to_linear
from ..errors import PlenodepthError
from ..io import read_image

FloatImage = NDArray[np.float32]

#: Photographs shipped inside scikit-image (all load offline).
PHOTOS: tuple[str, ...] = (
    "astronaut", "coffee", "chelsea", "rocket", "camera", "brick", "grass", "gravel",
    "hubble_deep_field", "immunohistochemistry", "retina", "coins", "horse", "clock", "moon",
    "colorwheel",
)  # fmt: skip
#: Procedural texture kinds (seeded).
PROCEDURAL: tuple[str, ...] = ("noise", "checker", "stripes", "colour_noise", "uniform")
KINDS: tuple[str, ...] = ("photo", "file", *PROCEDURAL)
#: Image suffixes accepted from a user's texture folder.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
#: Procedural textures are this many texels wide (tileable).
PROCEDURAL_SIZE = 512
#: Larger photographs are reduced to this width/height; finer detail would only alias.
MAX_TEXTURE_SIDE = 1024


@dataclass(frozen=True)
class TextureSpec:
    """Which texture and how it is laid onto a surface.

    ``kind``: ``photo`` (``name`` = a scikit-image sample), ``file`` (``name`` = an image path),
    or a procedural kind (``noise``, ``checker``, ``stripes``, ``colour_noise``, ``uniform``)
    generated from ``seed``. ``span_m`` is the physical width of one tile; ``rotation_rad`` and
    ``offset`` (in tiles) place it; the reflectance is ``gain * (mean + contrast (t - mean))``,
    so ``contrast`` near 0 makes a deliberately weak-texture (near-uniform) surface.
    """

    kind: str = "noise"
    name: str = ""
    seed: int = 0
    span_m: float = 0.25
    rotation_rad: float = 0.0
    offset: tuple[float, float] = (0.0, 0.0)
    gain: float = 1.0
    contrast: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise PlenodepthError(f"unknown texture kind {self.kind!r}; use one of {KINDS}")
        if self.kind == "photo" and self.name not in PHOTOS:
            raise PlenodepthError(f"unknown photo texture {self.name!r}; use one of {PHOTOS}")
        if not (np.isfinite(self.span_m) and self.span_m > 0):
            raise PlenodepthError(f"texture span must be > 0 m, got {self.span_m}")
        object.__setattr__(self, "offset", tuple(float(v) for v in self.offset))

    @property
    def weak(self) -> bool:
        """Deliberately weak texture (the pipeline's texture filter should reject it)."""
        return self.kind == "uniform" or self.contrast < 0.1

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["offset"] = list(self.offset)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TextureSpec:
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in data.items() if k in names}
        if "offset" in kwargs:
            kwargs["offset"] = tuple(kwargs["offset"])
        return cls(**kwargs)


# ------------------------------------------------------------------------------ colour
def image_to_linear(image: NDArray[Any]) -> FloatImage:
    """A stored 8/16-bit (or bool) grey/RGB image -> linear float32 RGB, reduced if very large."""
    a = np.asarray(image)
    if a.dtype == np.bool_:
        f = a.astype(np.float32)
    elif a.dtype == np.uint16:
        f = a.astype(np.float32) / 65535.0
    elif a.dtype == np.uint8:
        f = a.astype(np.float32) / 255.0
    else:
        f = np.clip(a.astype(np.float32), 0.0, 1.0)
    if f.ndim == 2:
        f = np.repeat(f[..., None], 3, axis=2)
    elif f.shape[2] == 4:
        f = f[..., :3]
    elif f.shape[2] != 3:
        raise PlenodepthError(f"texture has {f.shape[2]} channels; expected grey or RGB")
    h, w = f.shape[:2]
    if max(h, w) > MAX_TEXTURE_SIDE:
        k = MAX_TEXTURE_SIDE / max(h, w)
        f = cv2.resize(f, (round(w * k), round(h * k)), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(srgb_to_linear(f))


# ------------------------------------------------------------------------------ procedural
def _periodic_upsample(grid: NDArray[np.float64], size: int) -> NDArray[np.float64]:
    """Smooth (cubic spline) periodic upsampling of a lattice of random values."""
    n = grid.shape[0]
    return ndimage.zoom(grid, (size / n, size / n) + (1,) * (grid.ndim - 2), order=3,
                        mode="grid-wrap", grid_mode=True)


def _random_colours(rng: np.random.Generator, k: int) -> NDArray[np.float64]:
    # Saturated-ish, mid-to-bright reflectances (linear): real surfaces rarely exceed 0.9.
    return rng.uniform(0.05, 0.9, size=(k, 3)) ** 1.5


def value_noise(rng: np.random.Generator, size: int = PROCEDURAL_SIZE) -> FloatImage:
    """Multi-octave (fractal) value noise, tileable, coloured by a random two-colour ramp."""
    acc = np.zeros((size, size))
    amp, total = 1.0, 0.0
    persistence = rng.uniform(0.45, 0.7)
    for cells in (4, 8, 16, 32, 64, 128):
        acc += amp * _periodic_upsample(rng.standard_normal((cells, cells)), size)
        total += amp
        amp *= persistence
    acc = (acc - acc.mean()) / (acc.std() + 1e-12)
    t = np.clip(0.5 + 0.22 * acc, 0.0, 1.0)[..., None]
    lo, hi = _random_colours(rng, 2)
    chroma = 0.08 * _periodic_upsample(rng.standard_normal((32, 32, 3)), size)
    return np.clip(lo + (hi - lo) * t + chroma * t, 0.0, 1.0).astype(np.float32)


def checker(rng: np.random.Generator, size: int = PROCEDURAL_SIZE) -> FloatImage:
    """Checkerboard with a random number of squares per tile and two random colours."""
    n = int(rng.choice([4, 8, 16, 32]))
    idx = (np.arange(size) * n // size) % 2
    board = (idx[:, None] ^ idx[None, :]).astype(np.float64)[..., None]
    a, b = _random_colours(rng, 2)
    return (a + (b - a) * board).astype(np.float32)


def stripes(rng: np.random.Generator, size: int = PROCEDURAL_SIZE) -> FloatImage:
    """Sinusoidal or square-wave stripes; integer frequencies keep the tile periodic."""
    kx, ky = (int(k) for k in rng.integers(-24, 25, size=2))
    if kx == 0 and ky == 0:
        kx = 12
    yy, xx = np.mgrid[0:size, 0:size] / size
    phase = np.sin(2 * np.pi * (kx * xx + ky * yy))
    t = (phase > 0).astype(np.float64) if rng.random() < 0.5 else 0.5 + 0.5 * phase
    a, b = _random_colours(rng, 2)
    return (a + (b - a) * t[..., None]).astype(np.float32)


def colour_noise(rng: np.random.Generator, size: int = PROCEDURAL_SIZE) -> FloatImage:
    """Random colours on a coarse lattice: blocky (nearest) or smooth (cubic), tileable."""
    cells = int(rng.choice([16, 32, 64, 128]))
    lattice = _random_colours(rng, cells * cells).reshape(cells, cells, 3)
    if rng.random() < 0.5:
        img = np.repeat(np.repeat(lattice, size // cells, axis=0), size // cells, axis=1)
    else:
        img = _periodic_upsample(lattice, size)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def uniform(rng: np.random.Generator, size: int = PROCEDURAL_SIZE) -> FloatImage:
    """Near-uniform colour with a faint (2 %) low-frequency variation: a weak-texture surface."""
    base = _random_colours(rng, 1)[0]
    wobble = 1.0 + 0.02 * _periodic_upsample(rng.standard_normal((4, 4)), size)
    return np.clip(base * wobble[..., None], 0.0, 1.0).astype(np.float32)


_GENERATORS: dict[str, Callable[[np.random.Generator, int], FloatImage]] = {
    "noise": value_noise,
    "checker": checker,
    "stripes": stripes,
    "colour_noise": colour_noise,
    "uniform": uniform,
}


@lru_cache(maxsize=64)
def _photo(name: str) -> FloatImage:
    import skimage.data

    return image_to_linear(getattr(skimage.data, name)())


@lru_cache(maxsize=64)
def _file(path: str) -> FloatImage:
    return image_to_linear(read_image(path))


@lru_cache(maxsize=128)
def _procedural(kind: str, seed: int) -> FloatImage:
    # Texture randomness is keyed by the spec alone, so a scene re-renders from its JSON.
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), 7919])))
    return _GENERATORS[kind](rng, PROCEDURAL_SIZE)


def base_texture(spec: TextureSpec) -> FloatImage:
    """The raw tile of a spec (before gain and contrast), linear float32 ``(h, w, 3)``."""
    if spec.kind == "photo":
        return _photo(spec.name)
    if spec.kind == "file":
        return _file(spec.name)
    return _procedural(spec.kind, spec.seed)


def texture_image(spec: TextureSpec) -> FloatImage:
    """The tile with the spec's gain and contrast applied (linear reflectance in [0, 1])."""
    t = base_texture(spec)
    if spec.contrast != 1.0:
        mean = t.reshape(-1, 3).mean(axis=0)
        t = mean + spec.contrast * (t - mean)
    return np.clip(spec.gain * t, 0.0, 1.0).astype(np.float32)


def find_texture_files(folder: str | os.PathLike[str]) -> list[Path]:
    """Image files in a user's texture folder (sorted), or a clear error."""
    root = Path(folder)
    if not root.is_dir():
        raise PlenodepthError(f"{root}: texture folder not found")
    try:
        files = sorted(p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    except OSError as exc:
        raise PlenodepthError(f"{root}: cannot list texture folder ({exc.strerror})") from None
    if not files:
        raise PlenodepthError(
            f"{root}: no PNG/JPEG/TIFF images found; put texture photographs in this folder"
        )
    for p in files:  # fail now, not after an hour of rendering
        _file(str(p.resolve()))
    return files


# ------------------------------------------------------------------------------ library
class TextureLibrary:
    """Resolves texture specs to tensors and samples them; optionally offers user textures.

    ``user_files`` are image paths (see :func:`find_texture_files`) that scene sampling may pick.
    """

    def __init__(self, user_files: Sequence[str | os.PathLike[str]] = ()) -> None:
        self.user_files: tuple[str, ...] = tuple(str(Path(p).resolve()) for p in user_files)
        self._tensors: dict[TextureSpec, torch.Tensor] = {}

    @classmethod
    def from_folder(cls, folder: str | os.PathLike[str] | None) -> TextureLibrary:
        return cls(find_texture_files(folder) if folder is not None else ())

    def width_px(self, spec: TextureSpec) -> int:
        """Tile width in texels (procedural tiles are not generated just to ask)."""
        if spec.kind in PROCEDURAL:
            return PROCEDURAL_SIZE
        return int(base_texture(spec).shape[1])

    def tensor(self, spec: TextureSpec) -> torch.Tensor:
        """``(h, w, 3)`` float32 tensor of the spec's reflectance (cached)."""
        t = self._tensors.get(spec)
        if t is None:
            t = torch.from_numpy(np.ascontiguousarray(texture_image(spec)))
            self._tensors[spec] = t
        return t

    def sample(self, spec: TextureSpec, u_m: torch.Tensor, v_m: torch.Tensor) -> torch.Tensor:
        """Bilinear wrap-around lookup at surface coordinates ``(u, v)`` (m) -> ``(n, 3)``."""
        tex = self.tensor(spec)
        h, w = tex.shape[:2]
        c, s = float(np.cos(spec.rotation_rad)), float(np.sin(spec.rotation_rad))
        # Texel units: one tile (w texels) spans span_m along u; square texels along v.
        k = w / spec.span_m
        tu = (c * u_m - s * v_m) * k + spec.offset[0] * w - 0.5
        tv = (s * u_m + c * v_m) * k + spec.offset[1] * h - 0.5
        return bilinear_wrap(tex, tu, tv)


def bilinear_wrap(tex: torch.Tensor, tu: torch.Tensor, tv: torch.Tensor) -> torch.Tensor:
    """Bilinear sample of ``tex (h, w, 3)`` at texel coordinates (centres at integers), wrapped."""
    h, w = tex.shape[:2]
    flat = tex.reshape(-1, 3)
    x0f, y0f = torch.floor(tu), torch.floor(tv)
    fx = (tu - x0f).unsqueeze(1).to(tex.dtype)
    fy = (tv - y0f).unsqueeze(1).to(tex.dtype)
    x0 = torch.remainder(x0f.to(torch.int64), w)
    y0 = torch.remainder(y0f.to(torch.int64), h)
    x1 = torch.where(x0 + 1 == w, 0, x0 + 1)
    y1 = torch.where(y0 + 1 == h, 0, y0 + 1)
    r0, r1 = y0 * w, y1 * w
    top = flat[r0 + x0] * (1 - fx) + flat[r0 + x1] * fx
    bot = flat[r1 + x0] * (1 - fx) + flat[r1 + x1] * fx
    return top * (1 - fy) + bot * fy
