"""The maze task and the skill-level wrapper."""

from sb3_skills.envs.maze import PointMazeTaskEnv, read_layout

__all__ = ["PointMazeTaskEnv", "read_layout"]
