"""Result files: 16-bit depth PNG, colour-mapped preview with a scale bar, coloured PLY."""

from __future__ import annotations

import io
import os

import numpy as np
from numpy.typing import NDArray

from .io import atomic_write_bytes, encode_png

#: Vertex record of the PLY files: float x, y, z (metres) and uchar colour.
PLY_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                       ("r", "u1"), ("g", "u1"), ("b", "u1")])  # fmt: skip


def depth_to_png16(depth_m: NDArray[np.floating]) -> NDArray[np.uint16]:
    """Depth in metres -> uint16 millimetres (0 = invalid, clipped at 65.535 m)."""
    mm = np.where(np.isfinite(depth_m) & (depth_m > 0), np.rint(depth_m * 1e3), 0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


def depth_range(depth_m: NDArray[np.floating], lo_pct: float = 1, hi_pct: float = 99) -> tuple:
    """Robust display range (percentiles of the valid depths)."""
    d = depth_m[np.isfinite(depth_m) & (depth_m > 0)]
    if d.size == 0:
        return (0.0, 1.0)
    lo, hi = np.percentile(d, [lo_pct, hi_pct])
    return (float(lo), float(max(hi, lo + 1e-3)))


def preview_png(
    depth_m: NDArray[np.floating],
    title: str = "depth",
    vrange: tuple[float, float] | None = None,
    points: tuple[NDArray[np.floating], NDArray[np.floating]] | None = None,
    max_px: int = 1024,
) -> bytes:
    """PNG bytes of a colour-mapped depth map with a labelled scale bar in metres.

    ``points`` (xy (N, 2), z (N,)) overlays sparse depths with the same colour scale.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    h, w = depth_m.shape
    lo, hi = vrange if vrange is not None else depth_range(depth_m)
    scale = min(1.0, max_px / max(h, w))
    fig, ax = plt.subplots(figsize=(max(4, w * scale / 100 + 1.6), max(3, h * scale / 100 + 0.6)))
    cmap = matplotlib.colormaps["turbo_r"].with_extremes(bad="black")
    im = ax.imshow(np.ma.masked_invalid(depth_m), cmap=cmap, vmin=lo, vmax=hi,
                   interpolation="nearest")  # fmt: skip
    if points is not None:
        xy, z = points
        ax.scatter(xy[:, 0], xy[:, 1], c=z, cmap=cmap, vmin=lo, vmax=hi, s=4,
                   edgecolors="none")  # fmt: skip
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
    ax.set_title(title)
    ax.set_axis_off()
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    bar.set_label("depth [m]")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def write_depth_png(path: str | os.PathLike[str], depth_m: NDArray[np.floating]) -> None:
    atomic_write_bytes(path, encode_png(depth_to_png16(depth_m)))


def point_cloud(
    depth_m: NDArray[np.floating],
    rgb: NDArray[np.uint8],
    focal_px: float,
    principal_px: tuple[float, float],
    stride: int = 1,
) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
    """Camera-frame points (metres) of every valid pixel of a natural-frame depth map.

    ``X = (x - cx) Z / f``, ``Y = (y - cy) Z / f``, ``Z = depth`` (the natural frame's pinhole).
    """
    h, w = depth_m.shape
    ys, xs = np.mgrid[0:h:stride, 0:w:stride]
    z = depth_m[::stride, ::stride]
    ok = np.isfinite(z) & (z > 0)
    cx, cy = principal_px
    zz = z[ok].astype(np.float64)
    pts = np.stack([(xs[ok] - cx) * zz / focal_px, (ys[ok] - cy) * zz / focal_px, zz], axis=1)
    return pts.astype(np.float32), rgb[::stride, ::stride][ok].astype(np.uint8)


def ply_bytes(points: NDArray[np.float32], colours: NDArray[np.uint8]) -> bytes:
    """Binary little-endian PLY with float x, y, z and uchar red, green, blue."""
    n = len(points)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment plenodepth point cloud, metres, "
        f"camera frame (x right, y down, z forward)\nelement vertex {n}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    ).encode("ascii")
    rec = np.empty(n, dtype=PLY_VERTEX)
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["r"], rec["g"], rec["b"] = colours[:, 0], colours[:, 1], colours[:, 2]
    return header + rec.tobytes()


def read_ply(data: bytes) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
    """Parse what :func:`ply_bytes` writes (for tests and quick checks)."""
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii")
    n = int(next(line.split()[2] for line in header.splitlines() if line.startswith("element")))
    rec = np.frombuffer(data[end:], dtype=PLY_VERTEX, count=n)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
    return pts, np.stack([rec["r"], rec["g"], rec["b"]], axis=1)


def uncertainty_preview_png(uncertainty: NDArray[np.floating], max_px: int = 1024) -> bytes:
    """PNG bytes of a dense uncertainty map (expected relative error, 0-30 %, percent scale)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    h, w = uncertainty.shape
    scale = min(1.0, max_px / max(h, w))
    fig, ax = plt.subplots(figsize=(max(4, w * scale / 100 + 1.6), max(3, h * scale / 100 + 0.6)))
    cmap = matplotlib.colormaps["magma"].with_extremes(bad="black", over="white")
    im = ax.imshow(np.ma.masked_invalid(100.0 * uncertainty), cmap=cmap, vmin=0.0, vmax=30.0,
                   interpolation="nearest")  # fmt: skip
    ax.set_title("dense uncertainty (expected relative error)")
    ax.set_axis_off()
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, extend="max")
    bar.set_label("expected error [%]")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()
