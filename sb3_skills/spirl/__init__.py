"""SPiRL: SAC in skill space, regularised towards a learned skill prior."""

from sb3_skills.spirl.policies import MlpPolicy, SPiRLActor, SPiRLPolicy
from sb3_skills.spirl.spirl import SPiRL

__all__ = ["MlpPolicy", "SPiRL", "SPiRLActor", "SPiRLPolicy"]
