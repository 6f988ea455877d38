"""Skills learned from offline data: distributions, networks, the skill model, pretraining, checkpoints."""

from sb3_skills.skills.checkpoint import check_compatible, load_skills, save_skills
from sb3_skills.skills.distributions import SquashedDiagGaussian, kl_squashed
from sb3_skills.skills.model import SkillConfig, SkillModel

__all__ = [
    "SkillConfig",
    "SkillModel",
    "SquashedDiagGaussian",
    "check_compatible",
    "kl_squashed",
    "load_skills",
    "save_skills",
]
