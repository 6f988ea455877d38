"""The one table of algorithms: what ``--algo`` can run, and every fact the rest of the package needs of each.

Adding an algorithm is one :class:`AlgoSpec` entry in ``_SPECS`` below::

    AlgoSpec(
        name="skimo_no_cem",          # the --algo value and the run folder LOG_FOLDER/skimo_no_cem/
        algo_class=SkiMo,             # an SB3 BaseAlgorithm subclass
        label="SkiMo without planner (acts with its actor)",   # tables and plots
        color="tab:cyan",             # plots
        skill_method="skimo",         # "spirl" | "skimo": trains on SkillEnv with those skills; None: raw env
        takes_skills=True,            # the constructor takes ``skills=SkillModel`` and the loaded model
                                      # exposes it as ``model.skills`` (SPiRL, SkiMo)
        checkpoint=None,              # shipped checkpoint file in sb3_skills/skills/pretrained/;
                                      # None: the default of skill_method ("skimo.safetensors")
        config="skimo",               # sb3_skills/configs/<config>.yml; None: <name>.yml
        kwargs={"use_planner": False},  # what the variant changes, merged over the config file (dicts key by
                                        # key, so a shared config cannot undo the variant) and under -params
        paper={500_000: "0.78"},      # success the SkiMo paper reports, by env-step budget
    )

Hyperparameters are checked against ``algo_class.__init__``, so an entry needs nothing else. The order of
``_SPECS`` is the order of the tables and plots, and of ``scripts/benchmark.py``'s runs without ``--grid``
(``benchmarks/comparison.yml`` orders the README's comparison itself).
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

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"

# The budgets (env steps) at which the comparison reports success
BUDGETS = (500_000, 1_000_000, 1_500_000, 2_000_000)


@dataclass(frozen=True)
class AlgoSpec:
    """One ``--algo`` choice; see the module docstring for the meaning of each field."""

    name: str
    algo_class: type[BaseAlgorithm]
    label: str
    color: str
    skill_method: str | None = None
    takes_skills: bool = False
    checkpoint: str | None = None
    config: str | None = None
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    # Success rates that the SkiMo paper (Shi, Lim and Lee, CoRL 2022) reports on this maze, read off its
    # curves, by budget: "~0.05" about, "0.55-0.6" a range
    paper: Mapping[int, str] = field(default_factory=dict)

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
        """The zoo-style hyperparameter file shipped with the package, configs/<config or name>.yml."""
        return CONFIG_DIR / f"{self.config or self.name}.yml"


_NEVER = {budget: "~0" for budget in BUDGETS}

_SPECS = [
    AlgoSpec(
        "skimo",
        SkiMo,
        "SkiMo",
        "tab:blue",
        skill_method="skimo",
        takes_skills=True,
        paper={1_000_000: "0.57", 1_500_000: "0.96"},  # skimo.yml's deviations from the paper's code aside
    ),
    AlgoSpec(
        "skimo_authors",
        SkiMo,
        "SkiMo with its authors' settings",
        "tab:olive",
        skill_method="skimo",
        takes_skills=True,
        config="skimo",
        # SkiMo's code where skimo.yml deviates from it: E fine-tuned, samples from the warm start at std 2,
        # the drawn elite plus N(0, std^2) in training, the std floor from 0.5; and its score of R and Q
        # alone, which skimo.yml shares since log pi left it
        kwargs={
            "train_encoder": True,
            "planner_kwargs": {
                "init_from_actor": False,
                "exploration_noise": True,
                "actor_prior_coef": 0.0,
                "min_std_start": 0.5,
            },
        },
        paper={1_000_000: "0.57", 1_500_000: "0.96"},  # the paper's SkiMo ran its authors' code
    ),
    AlgoSpec(
        "skimo_no_cem",
        SkiMo,
        "SkiMo without planner (acts with its actor)",
        "tab:cyan",
        skill_method="skimo",
        takes_skills=True,
        config="skimo",
        kwargs={"use_planner": False},
        paper={500_000: "0.78"},
    ),
    AlgoSpec(
        "skimo_no_joint",
        SkiMo,
        "SkiMo without joint training",
        "tab:purple",
        skill_method="skimo",
        takes_skills=True,
        checkpoint="skimo_no_joint.safetensors",
        config="skimo",
        paper=_NEVER,
    ),
    AlgoSpec(
        "skimo_long",
        SkiMo,
        "SkiMo on longer-pretrained skills",
        "tab:pink",
        skill_method="skimo",
        takes_skills=True,
        # skimo's pretraining recipe (seed 0, batch 64, constant learning rate) run to 70k steps, not 40k;
        # the authors' maze model trained 140k steps at batch 512. It plans as skimo did when it ran, with
        # log pi in the score: skimo_log_pi on these skills
        checkpoint="skimo_long.safetensors",
        config="skimo",
        kwargs={"planner_kwargs": {"actor_prior_coef": 1.0}},
    ),
    AlgoSpec(
        "skimo_log_pi",
        SkiMo,
        "SkiMo with log pi in its plans' score",
        "tab:red",
        skill_method="skimo",
        takes_skills=True,
        config="skimo",
        # skimo's score until SkiMo's code's (R and Q alone) was measured not to fail without it
        # (docs/deviations.md): the one deviation that cost arithmetic, a third of a decision's FLOPs
        kwargs={"planner_kwargs": {"actor_prior_coef": 1.0}},
    ),
    AlgoSpec(
        "spirl",
        SPiRL,
        "SPiRL",
        "tab:orange",
        skill_method="spirl",
        takes_skills=True,
        paper={1_000_000: "~0.05", 1_500_000: "0.34", 2_000_000: "0.55-0.6"},
    ),
    AlgoSpec("skill_sac", SkillSAC, "SAC on skills, no prior", "tab:brown", skill_method="spirl"),
    AlgoSpec("sac", SAC, "SAC (flat)", "tab:gray"),
    AlgoSpec("tdmpc", SkiMo, "TD-MPC (flat SkiMo, H = 1)", "tab:green", paper=_NEVER),
]

ALGOS: dict[str, AlgoSpec] = {spec.name: spec for spec in _SPECS}


def get_algo(name: str) -> AlgoSpec:
    """The table's entry of ``name``; an unknown name is a one-sentence error listing the choices."""
    try:
        return ALGOS[name]
    except KeyError:
        raise UserError(f"Unknown algorithm {name!r}; choose one of {', '.join(sorted(ALGOS))}.") from None


def label_of(name: str) -> str:
    """The words tables and plots name ``name`` by; a name outside the registry stands for itself."""
    return ALGOS[name].label if name in ALGOS else name


def paper_value(text: str) -> float:
    """The number of a paper entry: ``"~0.05"`` -> 0.05, ``"0.55-0.6"`` -> 0.575."""
    low, _, high = text.lstrip("~").partition("-")
    return (float(low) + float(high or low)) / 2


def merge_hyperparams(base: Mapping[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``update``, dict values key by key (a variant's ``planner_kwargs`` changes only
    the keys it names)."""
    merged = dict(base)
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = merge_hyperparams(merged[key], value)
        else:
            merged[key] = value
    return merged
