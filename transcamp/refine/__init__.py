"""Geometric refinement of predicted poses against a map of the training views (docs/refine.md).

``build_map`` triangulates the training views from their known poses; ``refine_predictions``
turns predicted poses (the prior) into refined ones with a per-frame report.
"""

from transcamp.refine.absolute import FrameResult
from transcamp.refine.map import SceneMap, build_map, format_map_stats
from transcamp.refine.pipeline import RefineReport, format_report, read_report, refine_predictions
from transcamp.refine.settings import RefineSettings

__all__ = ["FrameResult", "RefineReport", "RefineSettings", "SceneMap", "build_map", "format_map_stats",
           "format_report", "read_report", "refine_predictions"]
