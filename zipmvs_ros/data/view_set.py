"""A reference view with GT depth, its source views and the depth bracket to search."""
from __future__ import annotations

from dataclasses import dataclass

from zipmvs_ros.core.frame import Frame


@dataclass
class ViewSet:
    """One multi-view stereo problem from a real dataset.

    Attributes:
        key: unique id, e.g. "middlebury/Adirondack" or "sevenscenes/000120".
        dataset: "middlebury" or "sevenscenes".
        group: scene name (Middlebury) or sequence name (7-Scenes).
        frames: reference first (with ``depth_gt``, NaN where unknown), then the sources.
        depth_min, depth_max: z-depth bracket of the reference (metres).
    """

    key: str
    dataset: str
    group: str
    frames: list[Frame]
    depth_min: float
    depth_max: float
