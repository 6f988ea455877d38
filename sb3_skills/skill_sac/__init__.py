"""SAC in skill space with its entropy bonus and no prior: the "skills without prior" baseline."""

from sb3_skills.skill_sac.skill_sac import SkillSAC

__all__ = ["SkillSAC"]
