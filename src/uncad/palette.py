"""The one colour palette of every figure (:mod:`uncad.viz`, :mod:`uncad.viz_figures`,
:mod:`uncad.viz_closed_loop`): a map class, an agent class or a role (ego, candidates, the
selected plan, ground truth) has the same colour in a sample render, a Fig. 4-5 panel and a
closed-loop strip.

The plan roles take the strong primaries (ego green, candidates blue, selected red, ground truth
gray); the map classes take colours none of them uses (divider orange, crossing purple, boundary
brown), so a boundary is never mistaken for the selected plan.
"""

from __future__ import annotations

from .scene import AgentClass, MapClass

# Map elements by class (predicted or ground truth drawn by class).
MAP_COLORS = {MapClass.DIVIDER: "#ff7f0e", MapClass.PED_CROSSING: "#9467bd", MapClass.BOUNDARY: "#8c564b"}
# Ground-truth agents by class.
AGENT_COLORS = {AgentClass.VEHICLE: "#59a14f", AgentClass.PEDESTRIAN: "#b07aa1", AgentClass.CYCLIST: "#edc948", AgentClass.OTHER: "#9c755f"}
# Roles.
EGO = "#2ca02c"  # the ego car and the path it drove
CANDIDATE = "#1f77b4"  # every plan candidate
SELECTED = "#d62728"  # the selected plan
GT = "#7f7f7f"  # the ground-truth / logged future (dashed)
HISTORY = "#555555"  # the ego's past positions
DETECTED = "#17becf"  # the planner's detected agents
GT_MAP = "#d9d9d9"  # the ground-truth map under a prediction
GT_BOX = "#bdbdbd"  # ground-truth boxes under a prediction, obstacles
DRIVABLE = "#e8e8e8"  # the drivable area
DRIVABLE_EDGE = "#bbbbbb"
AT_FAULT = "#d62728"  # closed loop: an at-fault collision, an off-road frame
NOT_AT_FAULT = "#ffbb78"  # closed loop: a collision the ego is not at fault for

__all__ = [
    "MAP_COLORS",
    "AGENT_COLORS",
    "EGO",
    "CANDIDATE",
    "SELECTED",
    "GT",
    "HISTORY",
    "DETECTED",
    "GT_MAP",
    "GT_BOX",
    "DRIVABLE",
    "DRIVABLE_EDGE",
    "AT_FAULT",
    "NOT_AT_FAULT",
]
