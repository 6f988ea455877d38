"""Offline data: the waypoint controller that makes it, Minari storage, and window sampling."""

from sb3_skills.data.controller import WaypointController, shortest_path
from sb3_skills.data.dataset import (
    DEFAULT_DATASET_ID,
    collect_dataset,
    load_dataset_sampler,
    load_episodes,
)
from sb3_skills.data.windows import Windows, WindowSampler

__all__ = [
    "DEFAULT_DATASET_ID",
    "WaypointController",
    "WindowSampler",
    "Windows",
    "collect_dataset",
    "load_dataset_sampler",
    "load_episodes",
    "shortest_path",
]
