"""Sparse metric depth at microlens centres: the common result of every sparse method."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, eq=False)
class SparseDepth:
    """One depth per microlens, located at its micro-image centre in the natural frame.

    ``xy`` (N, 2) pixels, ``z_m`` (N,) metres (NaN where the method gave none), ``texture`` (N,)
    the stack's texture score, ``kept`` (N,) bool after the texture / confidence filter,
    ``lens_index`` (N,) index into the capture's grid, ``score`` (N,) a method-specific
    confidence (higher is better), ``method`` a short name, ``uncertainty`` (N,) the expected
    absolute relative depth error where the method predicts one (else None).
    """

    xy: NDArray[np.float64]
    z_m: NDArray[np.float32]
    texture: NDArray[np.float32]
    kept: NDArray[np.bool_]
    lens_index: NDArray[np.intp]
    score: NDArray[np.float32] | None = None
    method: str = ""
    info: dict[str, Any] = field(default_factory=dict)
    uncertainty: NDArray[np.float32] | None = None

    def __post_init__(self) -> None:
        n = len(self.z_m)
        for name in ("xy", "texture", "kept", "lens_index"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"SparseDepth.{name} has {len(getattr(self, name))} rows, not {n}")

    def __len__(self) -> int:
        return len(self.z_m)

    @property
    def n_kept(self) -> int:
        return int(np.count_nonzero(self.kept))

    def selected(self) -> SparseDepth:
        """Only the kept points."""
        k = self.kept & np.isfinite(self.z_m)
        return SparseDepth(
            xy=self.xy[k], z_m=self.z_m[k], texture=self.texture[k], kept=self.kept[k],
            lens_index=self.lens_index[k], score=None if self.score is None else self.score[k],
            method=self.method, info=dict(self.info),
            uncertainty=None if self.uncertainty is None else self.uncertainty[k],
        )  # fmt: skip

    def to_csv(self) -> str:
        """``x,y,z_m,texture,kept`` rows (the ``sparse.csv`` of ``plenodepth predict``), plus an
        ``uncertainty`` column when the method predicts one."""
        rows = [
            f"{x:.3f},{y:.3f},{z:.6f},{t:.6g},{int(k)}"
            for (x, y), z, t, k in zip(self.xy, self.z_m, self.texture, self.kept, strict=True)
        ]
        header = "x,y,z_m,texture,kept"
        if self.uncertainty is not None:
            header += ",uncertainty"
            rows = [f"{r},{u:.5g}" for r, u in zip(rows, self.uncertainty, strict=True)]
        return "\n".join([header, *rows]) + "\n"

    def gt_at(self, depth_gt: NDArray[np.float32]) -> NDArray[np.float32]:
        """Ground truth at the points (see :func:`depth_at`)."""
        return depth_at(depth_gt, self.xy)


def depth_at(depth_map: NDArray[np.float32], xy: NDArray[np.floating]) -> NDArray[np.float32]:
    """A natural-frame depth map read at ``(N, 2)`` positions (nearest pixel).

    Nearest, not bilinear: bilinear reads would invent depths between the two sides of an
    occlusion edge.
    """
    h, w = depth_map.shape
    xi = np.clip(np.rint(xy[:, 0]).astype(np.intp), 0, w - 1)
    yi = np.clip(np.rint(xy[:, 1]).astype(np.intp), 0, h - 1)
    return depth_map[yi, xi]
