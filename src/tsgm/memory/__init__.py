"""Topological semantic graph memory: batched Algorithm 1 and the localisation metric."""

from tsgm.memory.graph import GraphBuilder, GraphConfig, GraphEvent, GraphState, Stat
from tsgm.memory.localization import (
    NodePositionRecorder,
    RevisitDetector,
    localization_accuracy,
    localization_correct,
)

__all__ = [
    "GraphBuilder",
    "GraphConfig",
    "GraphEvent",
    "GraphState",
    "NodePositionRecorder",
    "RevisitDetector",
    "Stat",
    "localization_accuracy",
    "localization_correct",
]
