"""Low-level env throughput: sb3_skills/PointMaze40-v0 against Gymnasium-Robotics' PointMaze_Large-v3.

Both envs are made with gym.make (default wrappers) and stepped with the same uniform random actions,
resetting at episode ends, in alternating rounds so that machine noise hits both alike; the figure is
the median over rounds. Also measures the data-collection rate of collect_data.py.

    python scripts/benchmark_env.py            # writes benchmarks/env_throughput.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import sb3_skills  # noqa: F401  (first: it silences Gymnasium-Robotics' import notice)
import gymnasium_robotics  # noqa: E402
from sb3_skills.common.cli import run_main
from sb3_skills.common.machine import machine_description
from sb3_skills.data.controller import WaypointController, free_cells
from sb3_skills.data.dataset import _datasets_root, collect_dataset, make_collection_env

gym.register_envs(gymnasium_robotics)


def steps_per_second(env: gym.Env, actions: np.ndarray) -> float:
    env.reset(seed=0)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - start)


def controller_success_rate(n_pairs: int, seed: int = 0) -> float:
    """Fraction of random start/goal cell pairs the waypoint controller reaches within 1600 steps."""
    env = make_collection_env("sb3_skills/PointMaze40-v0", max_steps=1600, arrival_radius=0.5)
    rng = np.random.default_rng(seed)
    cells = free_cells(env.unwrapped.walls).astype(np.float64)
    controller = WaypointController(env.unwrapped.walls, rng)
    reached = 0
    for _ in range(n_pairs):
        start, goal = cells[rng.choice(len(cells), size=2, replace=False)]
        obs, _ = env.reset(options={"start": start, "goal": goal})
        controller.plan(obs[:2], goal)
        terminated = truncated = False
        while not (terminated or truncated):
            obs, _, terminated, truncated, _ = env.step(controller.act(obs))
        reached += terminated
    return reached / n_pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=50_000, help="steps per env and round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--collect-episodes", type=int, default=200)
    parser.add_argument("--out", default="benchmarks/env_throughput.json")
    args = parser.parse_args()

    actions = np.random.default_rng(0).uniform(-1, 1, size=(args.steps, 2)).astype(np.float32)
    ours = gym.make("sb3_skills/PointMaze40-v0")
    theirs = gym.make("PointMaze_Large-v3")
    rates: dict[str, list[float]] = {"ours": [], "theirs": []}
    for _ in range(args.rounds):
        rates["ours"].append(steps_per_second(ours, actions))
        rates["theirs"].append(steps_per_second(theirs, actions))
    ours_rate, theirs_rate = float(np.median(rates["ours"])), float(np.median(rates["theirs"]))

    with tempfile.TemporaryDirectory() as root, _datasets_root(Path(root)):
        start = time.perf_counter()
        dataset = collect_dataset("bench/collect-v0", n_episodes=args.collect_episodes, progress=False)
        collect_rate = dataset.total_steps / (time.perf_counter() - start)

    result = {
        "pointmaze40_steps_per_s": round(ours_rate),
        "gymnasium_robotics_large_steps_per_s": round(theirs_rate),
        "ratio": round(ours_rate / theirs_rate, 3),
        "collect_steps_per_s": round(collect_rate),
        "controller_success_rate_100_pairs": controller_success_rate(100),
        "steps_per_round": args.steps,
        "rounds": args.rounds,
        "machine": machine_description(),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    run_main(main)
