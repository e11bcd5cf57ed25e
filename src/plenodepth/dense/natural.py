"""Natural (total-focus) image synthesis from the raw plenoptic image.

The natural frame (see :mod:`plenodepth.capture`) shows at pixel ``p`` the scene point on the
line from the main-lens centre through sensor point ``p``. That point's main-lens image lies on
the same line at virtual depth ``v``; microlens ``j`` (micro-image centre ``c_j``) images it at
raw position

    r = c_j + (p - c_j) k(v),     k(v) = (D + v B) / (v (D + B))  (~ 1 / v)

(the same factor as :meth:`plenodepth.optics.Camera.disparity_px`). So every micro-image holds a
patch of the natural image, demagnified by ``k(v_j)`` about its centre: the Lumsdaine-Georgiev
full-resolution rendering, with the patch size set by that lens's virtual depth. A natural pixel
is seen by every lens whose micro-image disc contains its ``r``; we blend the nearest 19 lenses
(centre, rings 1 and 2) with a smooth window over the disc and a weight favouring the lens type
that sees ``v`` sharply, as the multi-focus design intends.

The 19 candidates of a pixel depend only on the lattice cell that holds it, so the pixels are
grouped by cell once per grid (:func:`_cells`, a ``(cells, ~490)`` layout): each candidate slot is
then one lookup per *cell*, broadcast over its pixels, and one 4-channel ``cv2.remap`` (RGB plus
ones, which samples the interpolation weight with the colour). Blocks of 64 cells (tiles of about
8 x 8 lenses) go through all 19 slots in cache-sized arrays and run in threads; a (cell, slot)
pair whose lens cannot reach the cell is skipped. No loop runs per lens or per pixel.
:func:`render_natural_torch` is the same computation in torch, for a GPU.
"""

from __future__ import annotations

import functools
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from ..grid import RING1_OFFSETS, RING2_OFFSETS, MicrolensGrid, hex_round
from ..optics import Camera
from ..stacks.demosaic import lens_labels

_CANDIDATES = np.concatenate([np.zeros((1, 2), np.int64), RING1_OFFSETS, RING2_OFFSETS])
#: Cells rendered together: keeps each slot's temporaries (64 x ~490 px) in the L2 cache.
_BLOCK = 64


def fill_virtual_depth(
    grid: MicrolensGrid, v: NDArray[np.floating], valid: NDArray[np.bool_], iterations: int = 8
) -> NDArray[np.float64]:
    """Per-lens virtual depth with gaps filled from ring-1 neighbours (then the global median).

    Lenses without a trusted estimate (weak texture) still need a patch size; their neighbours'
    median is the best local guess.
    """
    v = np.where(valid & np.isfinite(v), v, np.nan).astype(np.float64)
    if not np.any(np.isfinite(v)):
        return np.full(len(v), 2.5)
    nb = grid.neighbours(1)
    for _ in range(iterations):
        missing = ~np.isfinite(v)
        if not missing.any():
            break
        vals = np.where(nb >= 0, v[np.where(nb >= 0, nb, 0)], np.nan)[missing]
        # Median of the finite neighbours; rows with none stay NaN for the next pass.
        vals = np.sort(vals, axis=1)  # NaNs sort last
        count = np.sum(np.isfinite(vals), axis=1)
        rows = np.arange(len(vals))
        lo = vals[rows, np.maximum((count - 1) // 2, 0)]
        hi = vals[rows, np.maximum(count // 2, 0)]
        v[missing] = np.where(count > 0, 0.5 * (lo + hi), np.nan)
    return np.where(np.isfinite(v), v, np.nanmedian(v))


@dataclass(frozen=True, eq=False)
class _Cells:
    """Every pixel grouped by the lattice cell that holds it (see :func:`_cells`)."""

    #: ``(H W,)`` position of each pixel in the flattened ``(n_cells, M)`` layout.
    source: NDArray[np.int64]
    #: ``(n_cells, M)`` pixel x and y of each cell's pixels (0 in the padding past its last).
    x: NDArray[np.float32]
    y: NDArray[np.float32]
    #: ``(n_cells, 19)`` candidate lens of each slot (-1: off the image).
    members: NDArray[np.int32]
    #: ``(n_cells,)`` whether the cell's own lattice site is a lens of the grid.
    real: NDArray[np.bool_]
    #: ``(19,)`` lower bound of the distance from any pixel of a cell to a slot's lens [px].
    near_px: NDArray[np.float64]


def _cells(grid: MicrolensGrid) -> _Cells:
    """Pixels grouped by their lattice cell, cached per grid.

    Cells of lenses on the image come first, in lens order; then the cells of lattice sites
    just off the image that still hold pixels (a band under half a pitch wide at the rim),
    whose candidates are looked up by lattice coordinates. Grouping turns every per-pixel
    table lookup of the renderer into one per cell, broadcast over the cell's pixels.
    """
    return _cells_cached(grid)


@functools.lru_cache(maxsize=4)
def _cells_cached(grid: MicrolensGrid) -> _Cells:
    w, h = grid.image_size
    own = lens_labels(grid).ravel()  # exactly hex_round of each pixel's axial coordinates
    rim = np.flatnonzero(own < 0)
    members = grid.stack_members(2)
    sites_xy = grid.centres
    if len(rim):
        own = own.copy()
        xy = np.stack([rim % w, rim // w], axis=1).astype(np.float64)
        sites, inverse = np.unique(hex_round(grid.xy_to_axial(xy)), axis=0, return_inverse=True)
        own[rim] = grid.n_lenses + inverse.ravel()
        members = np.vstack([members, grid.index_of(sites[:, None, :] + _CANDIDATES[None])])
        sites_xy = np.vstack([sites_xy, grid.axial_to_xy(sites)])
    n_cells = len(members)
    # Cells in square tiles of about 8 x 8 lenses, so that a block of cells is compact on the
    # image and its lenses reach about as far (most of its slots are then all or nothing).
    tile = 8.0 * grid.pitch_px
    perm = np.lexsort((sites_xy[:, 0], sites_xy[:, 1], np.floor(sites_xy[:, 0] / tile),
                       np.floor(sites_xy[:, 1] / tile)))  # fmt: skip
    rank = np.empty(n_cells, np.uint16 if n_cells <= 1 << 16 else np.int64)
    rank[perm] = np.arange(n_cells)
    cell = rank[own]
    order = np.argsort(cell, kind="stable")  # a radix sort for up to 65536 cells
    counts = np.bincount(cell, minlength=n_cells)
    width = max(int(counts.max()), 1)
    # Slot of pixel order[i] in its cell's row: i - (pixels in earlier cells).
    shift = np.arange(n_cells, dtype=np.int64) * width - (np.cumsum(counts) - counts)
    source = np.empty(len(order), np.int64)
    source[order] = np.arange(len(order), dtype=np.int64) + shift[cell[order]]
    x = np.zeros(n_cells * width, np.float32)
    y = np.zeros(n_cells * width, np.float32)
    x[source] = np.tile(np.arange(w, dtype=np.float32), h)
    y[source] = np.repeat(np.arange(h, dtype=np.float32), w)
    real = perm < grid.n_lenses
    near_px = np.linalg.norm(_CANDIDATES @ grid.basis, axis=1) - grid.pitch_px / np.sqrt(3.0)
    x, y = x.reshape(n_cells, width), y.reshape(n_cells, width)
    for arr in (source, x, y):
        arr.setflags(write=False)
    return _Cells(source, x, y, members[perm].astype(np.int32), real, near_px)


def render_natural(
    image: NDArray[np.floating],
    grid: MicrolensGrid,
    camera: Camera,
    lens_virtual_depth: NDArray[np.floating],
    border_px: float | None = None,
    focus_sigma_px: float = 1.0,
    device: str | None = None,
) -> NDArray[np.float32]:
    """Total-focus image ``(H, W, 3)`` float32 from a devignetted RGB raw ``(H, W, 3)``.

    ``lens_virtual_depth`` is one virtual depth per grid lens (fill gaps first with
    :func:`fill_virtual_depth`). ``border_px`` is the micro-image rim to ignore (default: the
    grid's ``lens_border_px`` + 1 px, since the rim is vignetted and mixes with the gap).
    Pixels no lens sees come out as 0. A torch ``device`` other than the CPU (``"cuda"``) runs
    :func:`render_natural_torch` there; None or ``"cpu"``: numpy and OpenCV.
    """
    if device is not None and _on_accelerator(device):
        return render_natural_torch(image, grid, camera, lens_virtual_depth, border_px,
                                    focus_sigma_px, device=device)  # fmt: skip
    img = np.ascontiguousarray(image, dtype=np.float32)
    h, w = img.shape[:2]
    k_lens, sharp, radius = _lens_terms(grid, camera, lens_virtual_depth, border_px,
                                        focus_sigma_px)  # fmt: skip
    cells = _cells(grid)
    reachable = _reachable(cells, radius / k_lens)
    # Per lens (row -1: no lens): centre, demagnification k, sharpness weight.
    tables = [
        np.append(np.asarray(a, np.float32), np.float32(0.0))
        for a in (grid.centres[:, 0], grid.centres[:, 1], k_lens, sharp)
    ]
    neg_inv_r2 = np.float32(-1.0 / (radius * radius))
    # RGB plus a channel of ones: one 4-channel remap (OpenCV's fast path) samples the colour
    # and, in channel 3, the interpolation weight that the normalisation divides by.
    img4 = cv2.cvtColor(img, cv2.COLOR_RGB2RGBA)  # alpha 1.0 for float images
    acc = np.zeros((*cells.x.shape, 4), np.float32)

    def render_block(start: int) -> None:
        """Cells ``start .. start + _BLOCK``: all 19 slots summed in cache-sized arrays, then
        normalised in place."""
        sl = slice(start, start + _BLOCK)
        xs, ys, members, usable = cells.x[sl], cells.y[sl], cells.members[sl], reachable[sl]
        block = acc[sl]
        for k in range(len(_CANDIDATES)):
            use = usable[:, k]
            n_use = int(np.count_nonzero(use))
            if not n_use:
                continue
            # Mostly reachable: every cell of the block, the others with zero weight (cheaper
            # than gathering the rows); else only the reachable cells.
            whole = 2 * n_use >= len(use)
            rows = slice(None) if whole else np.flatnonzero(use)
            lens = np.where(use, members[:, k], -1) if whole else members[rows, k]
            cx, cy, kk, sh = (t[lens][:, None] for t in tables)
            # r - c = (p - c) k: the raw offset from the slot lens's micro-image centre.
            ex = xs[rows] - cx
            ex *= kk
            ey = ys[rows] - cy
            ey *= kk
            # Smooth window (1 - |r - c|^2 / R^2)^2 over the patch disc, times sharpness.
            weight = ex * ex
            weight += ey * ey
            weight *= neg_inv_r2
            weight += np.float32(1.0)
            np.maximum(weight, np.float32(0.0), out=weight)
            weight *= weight
            weight *= sh
            ex += cx
            ey += cy
            sample = cv2.remap(img4, ex, ey, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            weight4 = cv2.merge([weight] * 4)
            if whole:
                cv2.accumulateProduct(sample, weight4, block)
            else:
                block[rows] += cv2.multiply(sample, weight4)
        # Normalise; pixels no lens sees (weight ~0) divide by inf and come out as 0.
        den = block[..., 3]
        den = np.where(den > 1e-6, den, np.float32(np.inf))
        cv2.divide(block, cv2.merge([den] * 4), dst=block)

    # numpy and OpenCV release the GIL: blocks of cells run in threads.
    n_threads = max(1, min(os.cpu_count() or 1, 4))
    with ThreadPoolExecutor(n_threads) as pool:
        list(pool.map(render_block, range(0, len(acc), _BLOCK)))
    # Whole 16-byte rows gather faster than 12-byte slices of them; OpenCV drops channel 3.
    rgba = np.take(acc.reshape(-1, 4), cells.source, axis=0).reshape(h, w, 4)
    return cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB)


def render_natural_torch(
    image: Any,
    grid: MicrolensGrid,
    camera: Camera,
    lens_virtual_depth: NDArray[np.floating],
    border_px: float | None = None,
    focus_sigma_px: float = 1.0,
    device: str = "cuda",
) -> NDArray[np.float32]:
    """:func:`render_natural` as torch operations on ``device`` (a GPU; any torch device works).

    The same cell layout, weights and candidate slots, all cells of a slot at once, sampled by
    ``grid_sample`` (bilinear, border clamped, like ``cv2.remap`` with ``BORDER_REPLICATE``).
    ``image`` is a numpy ``(H, W, 3)`` array or a tensor. Returns numpy ``(H, W, 3)`` float32;
    it matches :func:`render_natural` to float rounding (tests compare them on the CPU).
    """
    import torch
    from torch.nn.functional import grid_sample

    dev = torch.device(device)
    img = torch.as_tensor(image, dtype=torch.float32, device=dev)
    h, w = int(img.shape[0]), int(img.shape[1])
    k_lens, sharp, radius = _lens_terms(grid, camera, lens_virtual_depth, border_px,
                                        focus_sigma_px)  # fmt: skip
    cells = _cells(grid)
    reachable = torch.as_tensor(_reachable(cells, radius / k_lens), device=dev)
    members = torch.as_tensor(cells.members, dtype=torch.int64, device=dev)
    tables = [
        torch.as_tensor(np.append(np.asarray(a, np.float32), np.float32(0.0)), device=dev)
        for a in (grid.centres[:, 0], grid.centres[:, 1], k_lens, sharp)
    ]
    xs = torch.tensor(cells.x, device=dev)  # copies (the layout is read-only)
    ys = torch.tensor(cells.y, device=dev)
    # (1, 4, H, W): RGB plus ones, as in the numpy renderer.
    img4 = torch.cat([img, torch.ones_like(img[..., :1])], dim=-1).permute(2, 0, 1)[None]
    to_grid_x, to_grid_y = 2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)
    acc = torch.zeros((4, *xs.shape), dtype=torch.float32, device=dev)
    neg_inv_r2 = -1.0 / (radius * radius)
    for k in range(len(_CANDIDATES)):
        use = reachable[:, k]
        lens = torch.where(use, members[:, k], -1)
        cx, cy, kk, sh = (t[lens][:, None] for t in tables)
        ex = (xs - cx) * kk
        ey = (ys - cy) * kk
        weight = ((ex * ex + ey * ey) * neg_inv_r2 + 1.0).clamp_min(0.0).square() * sh
        where = torch.stack([(ex + cx) * to_grid_x - 1.0, (ey + cy) * to_grid_y - 1.0], dim=-1)
        sample = grid_sample(img4, where[None], mode="bilinear", padding_mode="border",
                             align_corners=True)[0]  # fmt: skip
        acc += sample * weight
    den = acc[3]
    den = torch.where(den > 1e-6, den, torch.full_like(den, float("inf")))
    rgb = (acc[:3] / den).reshape(3, -1).T
    source = torch.tensor(cells.source, device=dev)
    return rgb[source].reshape(h, w, 3).cpu().numpy()


def _on_accelerator(device: str) -> bool:
    """Whether ``device`` names a torch device other than the CPU (torch imported only then)."""
    if device == "cpu" or device.startswith("cpu:"):
        return False
    import torch

    return torch.device(device).type != "cpu"


def _lens_terms(
    grid: MicrolensGrid,
    camera: Camera,
    lens_virtual_depth: NDArray[np.floating],
    border_px: float | None,
    focus_sigma_px: float,
) -> tuple[NDArray[np.float32], NDArray[np.float32], float]:
    """Per lens: demagnification ``k(v)`` and sharpness weight; the patch disc radius [px]."""
    d_mm, b_mm = camera.mla_distance_mm, camera.sensor_distance_mm
    v = np.asarray(lens_virtual_depth, dtype=np.float64)
    k_lens = ((d_mm + v * b_mm) / (v * (d_mm + b_mm))).astype(np.float32)
    border = (grid.lens_border_px + 1.0) if border_px is None else border_px
    radius = float(camera.micro_image_radius_px - border)
    blur = camera.blur_radius_px(v, grid.types).astype(np.float32)
    # Sharpness weight with a floor, so a wrongly typed or unknown v never leaves a hole.
    sharp = (0.05 + np.exp(-0.5 * (blur / focus_sigma_px) ** 2)).astype(np.float32)
    return k_lens, sharp, radius


def _reachable(cells: _Cells, reach_px: NDArray[np.floating]) -> NDArray[np.bool_]:
    """``(n_cells, 19)``: whether the cell's slot lens can reach one of the cell's pixels.

    A slot's lens lies at least ``near_px`` from every pixel of the cell, and lens ``j``
    reaches natural pixels up to ``reach_px[j]`` (``R / k_j``) from its centre: a (cell, slot)
    pair whose lens cannot reach that far is skipped (most outer slots of a far scene). Cells
    of lattice sites off the image are always looked at.
    """
    reach = np.asarray(reach_px, np.float64)
    members = cells.members
    lens = members >= 0
    ok = np.where(lens, reach[np.maximum(members, 0)], 0.0) > cells.near_px[None, :]
    return lens & (ok | ~cells.real[:, None])


def psnr(a: NDArray[np.floating], b: NDArray[np.floating], peak: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(peak * peak / mse)
