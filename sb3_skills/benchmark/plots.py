"""The benchmark's pictures (scripts/plot.py): aggregated success curves and intervals from the JSON of
scripts/aggregate.py, and maze pictures of the grid's trained agents, SkiMo's plans among them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import matplotlib
import numpy as np
import torch as th
import yaml
from matplotlib.figure import Figure

from sb3_skills.benchmark.aggregate import RESERVED_KEYS
from sb3_skills.envs.picture import draw_task, new_figure
from sb3_skills.experiment.algos import ALGOS, AlgoSpec, get_algo, label_of, paper_value
from sb3_skills.experiment.callbacks import RESUME_FILE
from sb3_skills.experiment.envs import load_algo_skills
from sb3_skills.experiment.evaluate import rollout_episodes
from sb3_skills.experiment.run_folder import RunFolder, best_run, env_name
from sb3_skills.experiment.train import load_model
from sb3_skills.skills.skill_env import SkillEnv


def skip(what: str, why: str) -> None:
    """Says in one line that a picture is not drawn, and why."""
    print(f"skipped {what}: {why}")


# --- aggregate plots ----------------------------------------------------------------------------------


def plot_sample_efficiency(curves: dict[str, Any], out: Path) -> Figure:
    """IQM with 95% bands against env steps, of the evaluations and (dashed) of the training episodes where
    recorded; the paper's values, of training episodes, as crosses in the colour of the first algorithm that
    has them. Returns the figure it wrote to ``out``."""
    fig = new_figure(figsize=(11.5, 4.5))  # the legend, in the README's words, beside the axes
    ax = fig.subplots()
    crosses: set[tuple[int, str]] = set()  # SkiMo's and its authors' settings' are one paper's: drawn once
    for algo, curve in curves.items():
        if not curve["env_steps"]:
            continue
        color = ALGOS[algo].color if algo in ALGOS else None
        training = curve.get("training_episodes") or {}
        for protocol, line, alpha, of in (
            ("evaluations", "-", 0.2, curve), ("training episodes", "--", 0.1, training),
        ):  # fmt: skip
            if not of.get("env_steps"):
                continue
            steps = np.asarray(of["env_steps"]) / 1e6
            counts = of["n_seeds"]
            n = f"{min(counts)}-{max(counts)}" if len(set(counts)) > 1 else counts[0]
            marker = "." if len(steps) < 30 else None  # few points: show where they are
            label = f"{label_of(algo)}, {protocol} ({n} {'seed' if n == 1 else 'seeds'})"
            ax.plot(steps, of["iqm"], color=color, linestyle=line, marker=marker, label=label)
            ax.fill_between(steps, of["ci_low"], of["ci_high"], color=color, alpha=alpha, linewidth=0)
        for budget, text in (ALGOS[algo].paper if algo in ALGOS else {}).items():
            if not text.startswith("~") and (budget, text) not in crosses:  # "about 0" would clutter the axis
                crosses.add((budget, text))
                ax.plot(
                    budget / 1e6, paper_value(text), marker="x", color=color, markersize=8, linestyle="none"
                )
    paper = "paper (SkiMo, CoRL 2022), of training episodes"
    ax.plot([], [], marker="x", color="black", linestyle="none", label=paper)
    ax.set(xlabel="env steps (millions)", ylabel="success rate (IQM, 95% CI)", ylim=(-0.02, 1.02))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    return fig


def budgets_with_runs(success: dict[str, Any]) -> list[str]:
    """The budgets at which some algorithm has runs, smallest first."""
    budgets = {
        budget
        for algo, cells in success.items()
        if algo not in RESERVED_KEYS
        for budget, cell in cells.items()
        if cell.get("n_seeds", 0) > 0
    }
    return sorted(budgets, key=int)


def plot_intervals(success: dict[str, Any], out: Path) -> None:
    """The IQM and its 95% interval per algorithm, in one panel per budget with runs, the final budget last
    (rliable's interval-estimate picture, drawn here to share the [0, 1] axis and mark missing runs)."""
    budgets = budgets_with_runs(success)
    algos = [algo for algo in success if algo not in RESERVED_KEYS and any(
        success[algo].get(b, {}).get("n_seeds", 0) for b in budgets
    )]  # fmt: skip
    fig = new_figure(figsize=(2.6 * len(budgets) + 3.6, 0.45 * len(algos) + 1.3))
    axes = fig.subplots(1, len(budgets), sharey=True, squeeze=False)
    for ax, budget in zip(axes[0], budgets):
        for y, algo in enumerate(reversed(algos)):
            cell = success[algo].get(budget, {})
            if not cell.get("n_seeds"):
                ax.text(0.5, y, "no run got here", ha="center", va="center", fontsize=7, color="gray")
                continue
            low, high = cell["ci_low"], cell["ci_high"]
            width = max(high - low, 0.01)  # a point interval (all seeds equal) still shows
            ax.barh(
                y,
                width,
                left=min(low, 1.0 - width),
                height=0.6,
                color=ALGOS[algo].color if algo in ALGOS else "black",
                alpha=0.6,
            )
            ax.plot([cell["iqm"]] * 2, [y - 0.3, y + 0.3], color="black", linewidth=2)
            ax.text(1.02, y, f"n={cell['n_seeds']}", va="center", fontsize=7)
        ax.set(xlim=(-0.02, 1.02), title=f"{int(budget) / 1e6:g}M env steps")
        ax.title.set_fontsize(9)
        ax.grid(axis="x", alpha=0.3)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
    axes[0][0].set_yticks(range(len(algos)), [label_of(algo) for algo in reversed(algos)])
    fig.supxlabel("IQM of the eval success rate over seeds, 95% stratified-bootstrap interval", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=120)


# --- episodes -----------------------------------------------------------------------------------------


def model_file(run: RunFolder) -> Path | None:
    """The run's final model, else its newest checkpoint, else its best model; None if it has none."""
    final = run.path / f"{env_name(run.env)}.zip"
    if final.is_file():
        return final
    state = (
        yaml.safe_load((run.path / RESUME_FILE).read_text()) if (run.path / RESUME_FILE).is_file() else None
    )
    if isinstance(state, dict) and (run.path / str(state.get("model"))).is_file():
        return run.path / state["model"]
    best = run.path / "best_model.zip"
    return best if best.is_file() else None


def pick_run(runs: dict[tuple[str, int], list[RunFolder]], algo: str, seed: int) -> RunFolder | None:
    """The run of ``algo`` with ``seed``, else the lowest seed of ``algo`` that has a model."""
    candidates = sorted((s, best_run(group)) for (a, s), group in runs.items() if a == algo)
    for s, run in sorted(candidates, key=lambda item: (item[0] != seed, item[0])):
        if run is not None and model_file(run) is not None:
            return run
    return None


def load_for_rollout(run: RunFolder) -> tuple[AlgoSpec, Any, gym.Env, Path]:
    """The run's model on its env (a SkillEnv for skill algorithms), as scripts/evaluate.py builds them."""
    spec = get_algo(run.algo)
    path = model_file(run)
    assert path is not None
    model = load_model(spec, path, device="cpu")
    env: gym.Env = gym.make(run.env)
    if spec.takes_skills:
        env = SkillEnv(env, model.skills)
    elif spec.uses_skill_env:
        config = yaml.safe_load((run.path / "config.yml").read_text())
        env = SkillEnv(env, load_algo_skills(spec, config.get("skills")))  # type: ignore[arg-type]
    return spec, model, env, path


def skimo_rollout(
    model: Any, env: SkillEnv, seed: int
) -> tuple[dict[str, Any], list[tuple[np.ndarray, np.ndarray]]]:
    """One deterministic SkiMo episode (``rollout_episodes``, warm start included) and the (observation, plan)
    of every decision."""
    decisions: list[tuple[np.ndarray, np.ndarray]] = []

    def record(obs: np.ndarray, state: Any) -> None:
        if state is not None:
            decisions.append((np.asarray(obs).copy(), np.asarray(state)[0].copy()))

    (episode,) = rollout_episodes(model, env, 1, deterministic=True, seed=seed, on_decision=record)
    return episode, decisions


def episodes_for(run: RunFolder, n_episodes: int, seed: int) -> tuple[list[dict[str, Any]], str]:
    _, model, env, path = load_for_rollout(run)
    episodes = rollout_episodes(model, env, n_episodes, deterministic=True, seed=seed)
    return episodes, f"{run.algo} seed {run.seed}, {path.name} ({model.num_timesteps} env steps)"


def plot_episodes(
    runs: dict[tuple[str, int], list[RunFolder]],
    algos: list[str],
    seed: int,
    n_episodes: int,
    episode_seed: int,
    out: Path,
) -> bool:
    """Side by side, ``n_episodes`` deterministic episodes of each algorithm's run of ``seed``."""
    chosen = [(algo, pick_run(runs, algo, seed)) for algo in algos]
    missing = [algo for algo, run in chosen if run is None]
    present = [(algo, run) for algo, run in chosen if run is not None]
    if not present:
        skip(out.name, f"no run with a model of {', '.join(algos)} in the grid folder")
        return False
    if missing:
        print(f"{out.name}: no run with a model of {', '.join(missing)}; drawing the others")
    fig = new_figure(figsize=(5.5 * len(present), 5.8))
    axes = fig.subplots(1, len(present), squeeze=False)
    maze = gym.make(present[0][1].env).unwrapped
    for ax, (algo, run) in zip(axes[0], present):
        episodes, what = episodes_for(run, n_episodes, episode_seed)
        successes = [e["success"] for e in episodes]
        draw_task(
            maze, ax, trajectories=[e["trajectory"] for e in episodes],
            colors=["tab:blue" if s else "tab:orange" for s in successes],
            title=f"{what}\n{sum(successes)}/{len(episodes)} episodes reach the goal (blue)", linewidth=0.8,
        )  # fmt: skip
        ax.title.set_fontsize(9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    return True


# --- SkiMo's plans ------------------------------------------------------------------------------------


@th.no_grad()
def planned_positions(
    model: Any, obs: np.ndarray, plan: np.ndarray, use_skill_model: bool = False
) -> np.ndarray:
    """Positions (horizon + 1, 2) the plan's skills lead to in the model: h_0 = E(s), h_k+1 = D(h_k, z_k),
    each decoded by the skill model's observation decoder O (the first row is O(E(s)), s reconstructed).

    By default E and D are the world model's (D fine-tuned during training, E too unless frozen), so the
    picture shows what the planner believed; O was trained with the pretrained E, which ``use_skill_model``
    uses (with its D) instead.
    """
    policy = model.policy
    skills = policy.skills
    source = skills if use_skill_model else policy.world_model
    obs_t = th.as_tensor(np.asarray(obs, dtype=np.float32)[None], device=policy.device)
    h = source.encode(obs_t)
    latents = [h]
    for z in th.as_tensor(plan, dtype=th.float32, device=policy.device):
        h = source.next(h, z[None])
        latents.append(h)
    return skills.decode_obs(th.cat(latents)).cpu().numpy()[:, :2]


def plot_skimo_plan(run: RunFolder, seed: int, n_plans: int, use_skill_model: bool, out: Path) -> bool:
    """One episode of the SkiMo run from start seed ``seed``, with the plans of ``n_plans`` decisions."""
    _, model, env, path = load_for_rollout(run)
    skills = getattr(model.policy, "skills", None)
    if not getattr(model.policy, "use_planner", False) or skills is None or not skills.is_skimo:
        skip(
            out.name,
            f"{run.algo} in {run.path} has no planner with a skimo skill model (observation decoder)",
        )
        return False
    episode, decisions = skimo_rollout(model, env, seed)  # type: ignore[arg-type]
    if not decisions:
        skip(out.name, "the SkiMo episode made no planned decision")
        return False
    maze = env.unwrapped
    fig = new_figure(figsize=(7, 7))
    ax = fig.subplots()
    title = (
        f"{run.algo} seed {run.seed}, {path.name} ({model.num_timesteps} env steps): "
        f"{'reaches the goal' if episode['success'] else 'does not reach the goal'} in {episode['length']} "
        f"env steps\nblack: what happened; colours: plans of "
        f"{'the pretrained skill model' if use_skill_model else 'the world model'}"
        f" decoded by O, at {min(n_plans, len(decisions))} decisions"
    )
    draw_task(maze, ax, trajectories=[episode["trajectory"]], colors="black", title=title, linewidth=1.0)
    ax.title.set_fontsize(8)
    # the positions at the decisions: the start of each skill that was executed
    starts = np.array([obs[:2] for obs, _ in decisions])
    ax.plot(starts[:, 1], starts[:, 0], "k.", markersize=3)
    shown = np.unique(np.linspace(0, len(decisions) - 1, min(n_plans, len(decisions))).round().astype(int))
    cmap = matplotlib.colormaps["viridis"]
    for i, index in enumerate(shown):
        obs, plan = decisions[index]
        positions = planned_positions(model, obs, plan, use_skill_model)
        color = cmap(i / max(len(shown) - 1, 1))
        ax.plot(
            [obs[1], positions[0, 1]], [obs[0], positions[0, 0]], color=color, linewidth=0.6, linestyle=":"
        )
        ax.plot(
            positions[:, 1], positions[:, 0], color=color, marker="o", markersize=3, linewidth=1.4, alpha=0.9
        )
        ax.plot(obs[1], obs[0], marker="s", color=color, markersize=5)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    return True
