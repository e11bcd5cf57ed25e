"""plenodepth: single-shot dense metric depth from focused plenoptic cameras."""

from __future__ import annotations

__version__ = "0.1.0"
