"""The ``--algo`` registry: what the front end (scripts/train.py, scripts/evaluate.py) can run.

Adding an algorithm is one :class:`AlgoSpec` entry in ``_SPECS`` below::

    AlgoSpec(
        name="skimo_no_cem",          # the --algo value and the run folder LOG_FOLDER/skimo_no_cem/
        algo_class=SkiMo,             # an SB3 BaseAlgorithm subclass
        skill_method="skimo",         # "spirl" | "skimo": trains on SkillEnv with those skills; None: raw env
        takes_skills=True,            # the constructor takes ``skills=SkillModel`` and the loaded model
                                      # exposes it as ``model.skills`` (SPiRL, SkiMo)
        checkpoint=None,              # shipped checkpoint file in sb3_skills/skills/pretrained/;
                                      # None: the default of skill_method ("skimo.safetensors")
        config="skimo",               # zoo_configs/<config>.yml; None: zoo_configs/<name>.yml
        kwargs={"use_planner": False},  # constructor keywords of the variant, applied over the config file
    )                                   # (so a shared config cannot undo the variant) and under -params

Hyperparameters are checked against ``algo_class.__init__``, so an entry needs nothing else.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_skills.common.errors import UserError
from sb3_skills.skill_sac import SkillSAC
from sb3_skills.skills.checkpoint import PRETRAINED_DIR, default_checkpoint
from sb3_skills.skimo import SkiMo
from sb3_skills.spirl import SPiRL

CONFIG_DIR = Path(__file__).resolve().parents[2] / "zoo_configs"


@dataclass(frozen=True)
class AlgoSpec:
    """One ``--algo`` choice; see the module docstring for the meaning of each field."""

    name: str
    algo_class: type[BaseAlgorithm]
    skill_method: str | None = None
    takes_skills: bool = False
    checkpoint: str | None = None
    config: str | None = None
    kwargs: Mapping[str, Any] = field(default_factory=dict)

    @property
    def uses_skill_env(self) -> bool:
        """Whether the algorithm acts in skill space, on a SkillEnv around the low-level env."""
        return self.skill_method is not None

    def default_skills_path(self) -> Path:
        """The shipped skill checkpoint of this algorithm."""
        if self.skill_method is None:
            raise UserError(f"{self.name} trains on the raw env and uses no skill model.")
        if self.checkpoint is None:
            return default_checkpoint(self.skill_method)
        return PRETRAINED_DIR / self.checkpoint

    def config_path(self) -> Path:
        """The zoo-style hyperparameter file, zoo_configs/<config or name>.yml."""
        return CONFIG_DIR / f"{self.config or self.name}.yml"


_SPECS = [
    AlgoSpec("sac", SAC),
    AlgoSpec("skill_sac", SkillSAC, skill_method="spirl"),
    AlgoSpec("spirl", SPiRL, skill_method="spirl", takes_skills=True),
    AlgoSpec("skimo", SkiMo, skill_method="skimo", takes_skills=True),
    AlgoSpec("skimo_no_cem", SkiMo, skill_method="skimo", takes_skills=True, kwargs={"use_planner": False}),
    AlgoSpec("skimo_no_joint", SkiMo, skill_method="skimo", takes_skills=True, checkpoint="skimo_no_joint.safetensors"),
    AlgoSpec("tdmpc", SkiMo),  # flat TD-MPC: raw env, H = 1, no skill model
]

ALGOS: dict[str, AlgoSpec] = {spec.name: spec for spec in _SPECS}


def get_algo(name: str) -> AlgoSpec:
    """The registry entry of ``name``; an unknown name is a one-sentence error listing the choices."""
    try:
        return ALGOS[name]
    except KeyError:
        raise UserError(f"Unknown algorithm {name!r}; choose one of {', '.join(sorted(ALGOS))}.") from None
