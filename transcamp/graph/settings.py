"""The settings of a graph cache (:class:`GraphSettings`) and the hashes that name its folders."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass

from transcamp.config_keys import DEFAULTS
from transcamp.errors import TransCampError
from transcamp.graph.features import FEATURE_KEYS, METHODS
from transcamp.graph.matching import RANSAC_METHODS

CACHE_VERSION = 1  # in every hash: raise it when a file's content changes meaning
_DEFAULT = DEFAULTS["graph"]


@dataclass(frozen=True)
class GraphSettings:
    """Everything that changes the cached features, matches or assembled graphs."""

    features: str = _DEFAULT["features"]
    max_keypoints: int = _DEFAULT["max_keypoints"]
    long_side: int | None = _DEFAULT["long_side"]
    ratio: float = _DEFAULT["ratio"]
    min_inliers: int = _DEFAULT["min_inliers"]
    ransac: str = _DEFAULT["ransac"]
    threshold: float = _DEFAULT["threshold"]
    n_ref: int | None = _DEFAULT["n_ref"]
    use_intrinsics: bool = _DEFAULT["use_intrinsics"]
    two_view: bool = _DEFAULT["two_view"]
    corr_per_edge: int = _DEFAULT["corr_per_edge"]

    def __post_init__(self) -> None:
        if self.features not in METHODS:
            raise TransCampError(
                f"--features: unknown method {self.features!r} (choose from {', '.join(METHODS)})"
            )
        if self.ransac not in RANSAC_METHODS:
            raise TransCampError(f"--ransac: unknown method {self.ransac!r} (choose from {', '.join(RANSAC_METHODS)})")
        if self.max_keypoints < 1:
            raise TransCampError(f"--max-keypoints must be positive, got {self.max_keypoints}")
        if not 0 < self.ratio <= 1:
            raise TransCampError(f"--ratio must be in (0, 1], got {self.ratio}")
        if self.min_inliers < 1:
            raise TransCampError(f"--min-inliers must be positive, got {self.min_inliers}")
        if self.corr_per_edge < 1:
            raise TransCampError(f"corr_per_edge must be positive, got {self.corr_per_edge}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GraphSettings:
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})

    def feature_hash(self) -> str:
        return _hash({k: getattr(self, k) for k in FEATURE_KEYS})

    def match_hash(self) -> str:
        d = self.to_dict()
        d.pop("corr_per_edge")
        return _hash(d)

    def match_kwargs(self) -> dict:
        return {
            "ratio": self.ratio,
            "min_inliers": self.min_inliers,
            "two_view": self.two_view,
            "ransac": self.ransac,
            "threshold": self.threshold,
            "n_ref": self.n_ref,
        }


def _hash(d: dict) -> str:
    blob = json.dumps({"version": CACHE_VERSION, **d}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:12]
