"""Local mapping: a DSO/D3VO-style photometric bundle adjustment over a sliding keyframe window.

Keyframes in (pose, image, the depth source's depth), refined keyframe poses and depth out; see
:mod:`vo.mapping.window` and ``docs/mapping.md``.
"""

from vo.mapping.config import BAConfig
from vo.mapping.window import LocalMapper, MapperUpdate, RetiredKeyframe

__all__ = ["BAConfig", "LocalMapper", "MapperUpdate", "RetiredKeyframe"]
