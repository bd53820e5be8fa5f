"""The settings of geometric refinement (config section ``refine``) as one frozen dataclass.

Pixel thresholds are in pixels of the feature images (``graph.long_side``), the resolution the
keypoints were detected at, so they mean the same keypoint precision whatever the image size.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from transcamp.config_keys import DEFAULTS
from transcamp.errors import TransCampError

_D = DEFAULTS["refine"]
# the keys that change the triangulated map (the rest only change how queries are refined)
WINDOW_ADJUST = ("rescued", "all", "none")
MAP_KEYS = ("map_neighbours", "map_view_angle", "map_max_error", "min_parallax_deg", "min_track")


@dataclass(frozen=True)
class RefineSettings:
    """See ``config_keys.DEFAULTS['refine']`` and docs/refine.md for the meaning of every key."""

    map_neighbours: int = _D["map_neighbours"]
    map_view_angle: float = _D["map_view_angle"]
    map_max_error: float = _D["map_max_error"]
    min_parallax_deg: float = _D["min_parallax_deg"]
    min_track: int = _D["min_track"]
    views: int = _D["views"]
    view_angle: float = _D["view_angle"]
    verify: bool = _D["verify"]
    threshold: float = _D["threshold"]
    min_inliers: int = _D["min_inliers"]
    min_inlier_ratio: float = _D["min_inlier_ratio"]
    max_shift: float | None = _D["max_shift"]
    max_shift_extent: float = _D["max_shift_extent"]
    max_rotation_deg: float = _D["max_rotation_deg"]
    reselect: int = _D["reselect"]
    retrieval_fallback: bool = _D["retrieval_fallback"]
    window: bool = _D["window"]
    neighbour_views: bool = _D["neighbour_views"]
    window_adjust: str = _D["window_adjust"]
    window_min_inliers: int = _D["window_min_inliers"]
    window_iterations: int = _D["window_iterations"]
    window_max_change: float = _D["window_max_change"]
    ransac_iterations: int = _D["ransac_iterations"]
    seed: int = _D["seed"]

    def __post_init__(self) -> None:
        for key in ("map_neighbours", "views", "min_track", "min_inliers", "window_min_inliers",
                    "ransac_iterations"):
            if getattr(self, key) < (2 if key == "min_track" else 1):
                raise TransCampError(f"refine.{key} must be >= {2 if key == 'min_track' else 1}, "
                                     f"got {getattr(self, key)}")
        if self.reselect < 0:
            raise TransCampError(f"refine.reselect must be >= 0, got {self.reselect}")
        for key in ("map_max_error", "threshold", "max_shift_extent", "max_rotation_deg", "map_view_angle",
                    "view_angle", "window_max_change"):
            if not getattr(self, key) > 0:
                raise TransCampError(f"refine.{key} must be positive, got {getattr(self, key)}")
        if not 0 <= self.min_inlier_ratio <= 1:
            raise TransCampError(f"refine.min_inlier_ratio must be in [0, 1], got {self.min_inlier_ratio}")
        if self.window_adjust not in WINDOW_ADJUST:
            raise TransCampError(f"refine.window_adjust must be one of {', '.join(WINDOW_ADJUST)}, "
                                 f"got {self.window_adjust!r}")
        if self.max_shift is not None and not self.max_shift > 0:
            raise TransCampError(f"refine.max_shift must be positive or null, got {self.max_shift}")

    @classmethod
    def from_config(cls, section: dict | None) -> RefineSettings:
        """From a config's ``refine`` section (missing keys take the defaults; unknown keys are errors)."""
        section = dict(section or {})
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(section) - known)
        if unknown:
            raise TransCampError(f"refine: unknown setting(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        return cls(**section)

    def map_dict(self) -> dict:
        return {k: getattr(self, k) for k in MAP_KEYS}

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
