"""SkillSAC: SB3's SAC acting in skill space (a SkillEnv), counting low-level env steps."""

from __future__ import annotations

from stable_baselines3 import SAC

from sb3_skills.common.env_steps import EnvStepCountingMixin


class SkillSAC(EnvStepCountingMixin, SAC):
    """SAC on a :class:`~sb3_skills.SkillEnv`, with SAC's entropy bonus and no skill prior.

    The paper's "skills without prior" comparison: same skills as SPiRL, but the actor starts from scratch
    and explores with SAC's maximum-entropy objective. Only the step counting differs from SB3's SAC:
    ``num_timesteps``, ``learning_starts``, callbacks and the progress bar are in low-level env steps.
    """
