"""Renderers behind one interface: `create_renderer("auto"|"gl"|"torch", device)` -> `Renderer`.

Both backends give the same masks and depths (camera z in mm) under the library's pixel convention
(pixel (i, j) samples u = j, v = i); see base.py for the output contract.
"""

from .base import Light, Renderer, RenderOutput, create_renderer

__all__ = ["Light", "Renderer", "RenderOutput", "create_renderer"]
