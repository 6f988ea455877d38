"""scripts/evaluate.py: a trained model run on its env, its success rate and return, and a picture of its
episodes."""

from __future__ import annotations

import argparse
import collections.abc
import dataclasses
import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_skills.common.errors import UserError
from sb3_skills.envs.picture import draw_task
from sb3_skills.experiment.algos import ALGOS, get_algo
from sb3_skills.experiment.cli import add_num_threads_argument, configure_torch, run_main
from sb3_skills.experiment.envs import DEFAULT_ENV, add_env_arguments, check_env_id, load_algo_skills
from sb3_skills.experiment.run_folder import BEST_MODEL_FILE, CONFIG_FILE, final_model_path, read_yaml
from sb3_skills.experiment.train import load_model
from sb3_skills.skills.checkpoint import resolve_device
from sb3_skills.skills.skill_env import SkillEnv
from sb3_skills.skimo.planner import PlannerConfig


def evaluate_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description="Runs a trained model on its env, prints success rate and mean return, draws the "
        "episodes.",
    )
    parser.add_argument("path", help="a run folder (LOG_FOLDER/ALGO/ENV_N) or a model zip")
    parser.add_argument(
        "--algo",
        default=None,
        help=f"algorithm of a zip outside a run folder: {', '.join(sorted(ALGOS))} (default: the run's)",
    )
    add_env_arguments(parser, default=None)
    parser.add_argument(
        "--skills", default=None, help="skill checkpoint for skill_sac-like algorithms (default: the run's)"
    )
    parser.add_argument("--best", action="store_true", help="load best_model.zip instead of the final model")
    parser.add_argument("--n-episodes", type=int, default=10, help="episodes to run (default: 10)")
    parser.add_argument("--stochastic", action="store_true", help="sample actions instead of the policy mean")
    parser.add_argument("--seed", type=int, default=0, help="seed of the episodes' start states (default: 0)")
    parser.add_argument(
        "--picture", default=None, help="PNG of the episodes (default: evaluation.png next to the model)"
    )
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto (default: cpu)")
    add_num_threads_argument(parser)
    planner = parser.add_argument_group("planning models (skimo and its variants, tdmpc)")
    planner.add_argument(
        "--no-planner",
        action="store_true",
        help="act with the actor alone, which the planner otherwise refines",
    )
    planner.add_argument(
        "--planner-kwargs",
        type=_json_object,
        default=None,
        metavar="JSON",
        help="planner settings over the model's, e.g. '{\"actor_prior_coef\": 0.0}' (PlannerConfig fields)",
    )
    return parser


def _json_object(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"not JSON ({err.msg}): {text}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"a JSON object of planner settings is needed, not {text}")
    return value


def set_planning(
    model: BaseAlgorithm, name: str, no_planner: bool, planner_kwargs: dict[str, Any] | None
) -> None:
    """Turns the planner of a planning model off, or changes its settings (a one-sentence error for a model
    without a planner or an unknown setting)."""
    if not no_planner and planner_kwargs is None:
        return
    policy = model.policy
    if not hasattr(policy, "planner"):
        raise UserError(f"--no-planner and --planner-kwargs are for planning models; {name} has no planner.")
    if no_planner:
        policy.use_planner = False
    if planner_kwargs is not None:
        policy.planner.config = PlannerConfig.from_kwargs(
            {**dataclasses.asdict(policy.planner.config), **planner_kwargs}
        )


def resolve_model(path: Path, algo: str | None, best: bool) -> tuple[Path, dict[str, Any]]:
    """The model zip of a run folder or zip path, and the run's config.yml (empty outside a run folder)."""
    if not path.exists():
        raise UserError(f"{path} does not exist.")
    run_dir = path if path.is_dir() else path.parent
    config = read_yaml(run_dir / CONFIG_FILE)
    config = config if isinstance(config, dict) else {}
    if path.is_dir():
        if not config:
            raise UserError(f"{path} is not a run folder (it has no config.yml).")
        path = run_dir / BEST_MODEL_FILE if best else final_model_path(run_dir, config["env"])
        if not path.is_file():
            raise UserError(f"The run folder {run_dir} has no {path.name}.")
    elif path.suffix != ".zip":
        raise UserError(f"{path} is neither a run folder nor a .zip model.")
    if algo is None and "algo" not in config:
        raise UserError(f"{path} is outside a run folder; say which algorithm made it with --algo.")
    return path, config


def rollout_episodes(
    model: BaseAlgorithm,
    env: gym.Env,
    n_episodes: int,
    deterministic: bool,
    seed: int,
    on_decision: collections.abc.Callable[[np.ndarray, Any], None] | None = None,
) -> list[dict[str, Any]]:
    """Runs ``n_episodes`` with ``model.predict``; each: success, return, env steps, low-level observations.

    ``predict``'s recurrent state goes back in with ``episode_start``, as in SB3's ``evaluate_policy``, so a
    planner warm-starts from its previous plan as it does in the evaluations during training.
    ``on_decision(obs, state)`` sees every observation acted on and the state ``predict`` returned for it.
    """
    episodes = []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        observations = [obs]
        total, steps, done, info = 0.0, 0, False, {}
        state, episode_start = None, np.ones(1, dtype=bool)
        while not done:
            action, state = model.predict(
                obs, state=state, episode_start=episode_start, deterministic=deterministic
            )
            episode_start = np.zeros(1, dtype=bool)
            if on_decision is not None:
                on_decision(obs, state)
            obs, reward, terminated, truncated, info = env.step(action)
            observations.append(obs)
            total += float(reward)
            steps += info.get("low_level_steps", 1)
            done = terminated or truncated
        trajectory = env.episode_observations if isinstance(env, SkillEnv) else np.asarray(observations)
        episodes.append(
            {
                "success": bool(info.get("is_success", False)),
                "return": total,
                "length": steps,
                "trajectory": trajectory,
            }
        )
    return episodes


def evaluate(args: argparse.Namespace) -> dict[str, Any]:
    """Runs scripts/evaluate.py: loads the model, runs the episodes, prints and draws them."""
    if args.n_episodes < 1:
        raise UserError(f"--n-episodes must be at least 1, got {args.n_episodes}.")
    model_path, config = resolve_model(Path(args.path), args.algo, args.best)
    configure_torch(args.num_threads)
    spec = get_algo(args.algo or config["algo"])
    env_id = args.env or config.get("env", DEFAULT_ENV)
    check_env_id(env_id, args.gym_packages)
    model = load_model(spec, model_path, device=str(resolve_device(args.device)))
    set_planning(model, spec.name, args.no_planner, args.planner_kwargs)
    env = gym.make(env_id)
    if spec.takes_skills:
        env = SkillEnv(env, model.skills)  # type: ignore[attr-defined]
    elif spec.uses_skill_env:
        skills = load_algo_skills(spec, args.skills or config.get("skills"))
        env = SkillEnv(env, skills)  # type: ignore[arg-type]
    episodes = rollout_episodes(model, env, args.n_episodes, not args.stochastic, args.seed)
    successes = [e["success"] for e in episodes]
    returns = [e["return"] for e in episodes]
    result = {
        "model": str(model_path),
        "episodes": len(episodes),
        "success_rate": float(np.mean(successes)),
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "mean_length": float(np.mean([e["length"] for e in episodes])),
    }
    if hasattr(model.policy, "planner"):  # how a planning model acted: its actor alone, or these settings
        planner = model.policy.planner.config
        result["planner"] = dataclasses.asdict(planner) if model.policy.use_planner else "off"
    print(
        f"{spec.name}{' (actor alone)' if args.no_planner else ''} {model_path}: "
        f"success rate {result['success_rate']:.2f} "
        f"({sum(successes)}/{len(episodes)}), "
        f"mean return {result['mean_return']:.2f} +/- {result['std_return']:.2f}, "
        f"mean length {result['mean_length']:.0f} env steps"
    )
    maze = env.unwrapped
    picture = Path(args.picture) if args.picture else model_path.parent / "evaluation.png"
    if hasattr(maze, "walls"):
        ax = draw_task(
            maze,
            trajectories=[e["trajectory"] for e in episodes],
            colors=["tab:blue" if s else "tab:orange" for s in successes],
            linewidth=0.8,
            title=f"{spec.name}: {sum(successes)}/{len(episodes)} episodes reach the goal (blue)",
        )
        picture.parent.mkdir(parents=True, exist_ok=True)
        ax.figure.savefig(picture, dpi=120, bbox_inches="tight")
        result["picture"] = str(picture)
        print(f"Saved the picture of the episodes to {picture}")
    return result


def main() -> None:
    """``python -m sb3_skills.experiment.evaluate`` (or ``sb3-skills-evaluate``): scripts/evaluate.py,
    installed."""
    run_main(lambda: evaluate(evaluate_parser().parse_args()))


if __name__ == "__main__":
    main()
