"""Learning curves of run folders: evaluation success rate and return against env steps."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from sb3_skills.common.errors import UserError
from sb3_skills.envs.picture import new_figure
from sb3_skills.experiment.run_folder import EVALUATIONS_FILE, read_evaluations


@dataclass(frozen=True)
class EvalCurve:
    """One run's evaluations: env steps (n,), success rate (n,), mean return (n,)."""

    label: str
    env_steps: np.ndarray
    success_rate: np.ndarray
    mean_return: np.ndarray


def load_eval_curve(run_folder: str | Path) -> EvalCurve:
    """The curve of a run folder's ``evaluations.npz``, labelled ``ALGO seed N`` from its ``config.yml``."""
    run_folder = Path(run_folder)
    path = run_folder / EVALUATIONS_FILE
    if not path.is_file():
        raise UserError(f"{run_folder} has no {EVALUATIONS_FILE}; is it a run folder of scripts/train.py?")
    data = read_evaluations(run_folder)
    if data is None or not {"timesteps", "successes", "results"} <= data.keys():
        raise UserError(f"{path} is truncated or corrupt; its run's evaluations cannot be read.")
    config_path = run_folder / "config.yml"
    config = yaml.safe_load(config_path.read_text()) if config_path.is_file() else {}
    label = f"{config.get('algo', run_folder.parent.name)} seed {config.get('seed')}"
    return EvalCurve(
        label=label,
        env_steps=data["timesteps"],
        success_rate=data["successes"].mean(axis=1),
        mean_return=data["results"].mean(axis=1),
    )


def plot_eval_curves(curves: list[EvalCurve], out: str | Path, title: str | None = None) -> None:
    """Two panels, success rate and mean return against env steps, one line per run."""
    fig = new_figure(figsize=(11, 4))
    success_ax, return_ax = fig.subplots(1, 2)
    for curve in curves:
        success_ax.plot(curve.env_steps, curve.success_rate, marker=".", label=curve.label)
        return_ax.plot(curve.env_steps, curve.mean_return, marker=".", label=curve.label)
    success_ax.set(xlabel="env steps", ylabel="eval success rate", ylim=(-0.02, 1.02))
    return_ax.set(xlabel="env steps", ylabel="eval mean return")
    for ax in (success_ax, return_ax):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
