"""Topological semantic graph memory: batched Algorithm 1 and the localisation metric."""

from tsgm.memory.graph import GraphBuilder, GraphConfig, GraphEvent, GraphState, Stat
from tsgm.memory.localization import (
    NodePositionRecorder,
    localization_accuracy,
    localization_correct,
)

__all__ = [
    "GraphBuilder",
    "GraphConfig",
    "GraphEvent",
    "GraphState",
    "NodePositionRecorder",
    "Stat",
    "localization_accuracy",
    "localization_correct",
]
