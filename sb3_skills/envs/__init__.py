"""The maze task and the skill-level wrapper."""

from sb3_skills.envs.maze import PointMazeTaskEnv, read_layout
from sb3_skills.envs.skill_env import SkillEnv

__all__ = ["PointMazeTaskEnv", "SkillEnv", "read_layout"]
