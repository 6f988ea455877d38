"""SkiMo's speed against the arithmetic limit of the machine, with the shipped SkiMo skill checkpoint,
written to benchmarks/planner.json (benchmarks/planner_cuda.json with ``--device cuda``).

- ``peak_gflops``: the machine's float32 matrix-multiply rate, measured in the same run and thread count:
  the best of a large square product and the products of the planner's own layers (``peak_gflops_by_shape``);
- ``ms_per_decision``: one CEM decision at full settings (6 iterations, 512 + 25 candidates, horizon 10,
  64 elites, with exploration and warm start), median over decisions; ``ms_per_decision_by_horizon`` the
  same per horizon;
- ``gflop_per_decision``: that decision's floating-point work, counted by ``torch.utils.flop_counter`` (the
  products; the ELUs and the rest are not counted); ``achieved_gflops``: that work over the fastest decision,
  and ``efficiency`` = achieved / peak (the peak is likewise the fastest of its repeats);
  ``achieved_gflop_per_s``: the work over the median decision;
- ``hidden_layer``: the ceiling of ``efficiency`` for layers computed as the world model computes them: one
  hidden layer ELU(W x + b) at the planner's shape, its product alone, and ``efficiency_ceiling`` = the
  layer's rate / peak (the ELU and the bias are passes over memory that the product count leaves out);
  ``torch_layer_gflops`` the same layer on the torch path;
- ``bias_elu``: ``native`` where the hidden layers' bias and ELU ran in the compiled kernel
  (:mod:`sb3_skills.skimo.native`), else ``torch``; ``torch_path`` the full-settings decision measured again
  on the torch path in the same run (its ``speedup`` = its time / the native one's), the reference for the
  kernel's gain on this machine;
- ``ms_per_update``: one gradient update (model, actor and KL coefficient) at batch 128 x N = 10 skills;
- ``train_env_steps_per_s``: a whole SkiMo run (SkillEnv, planning at full horizon, updates at the default
  cadence of 10 every 500 env steps), timed after a short warm-up that fills the buffer;
- ``estimated_minutes_per_1m_env_steps``: 1M env steps with the planner's schedules (the horizon grows
  1 -> 10), from the per-horizon decision costs, the update cost and the measured env and warm-up cost per
  step.

The hyperparameters are those of ``--algo`` (default ``skimo``: its config file with the registry's kwargs,
as ``scripts/train.py --algo skimo`` runs it), its planner fields overridden by ``--planner-kwargs``
(:class:`~sb3_skills.skimo.planner.PlannerConfig` fields as JSON). The planner of each of ``--variants``
(default ``skimo_authors``, SkiMo's code's settings: the value without the actor's log-likelihood, samples
from the warm-start mean at std 2, TD-MPC's exploration noise; and ``skimo_log_pi``, skimo's planner with
the actor's log-likelihood added to its value), with the same ``--planner-kwargs``, is measured too, under
``variants``; its ``estimated_minutes_per_1m_env_steps`` counts ``--algo``'s update cost.

On CPU with one torch thread (``--num-threads``, default 1) times are the process's CPU time: on a machine
shared with other jobs that is what the run costs a core of its own (wall-clock times, which count the other
jobs' turns too, are under ``wall_clock``). With more threads, or on the GPU, times are wall-clock.

    PYTHONPATH=. python scripts/benchmark_planner.py                  # about 4 minutes
    PYTHONPATH=. python scripts/benchmark_planner.py --device cuda    # -> benchmarks/planner_cuda.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from torch.utils.flop_counter import FlopCounterMode

import sb3_skills  # noqa: F401  (registers the env)
from sb3_skills.benchmark.machine import machine_description
from sb3_skills.common.errors import UserError
from sb3_skills.experiment.algos import get_algo
from sb3_skills.experiment.cli import configure_torch, run_main
from sb3_skills.experiment.hyperparams import algo_hyperparams, prepare_hyperparameters
from sb3_skills.skills import SkillEnv, load_skills
from sb3_skills.skimo import SkiMo, native
from sb3_skills.skimo.planner import PlannerConfig
from sb3_skills.skimo.world_model import linear_elu_

ENV_ID = "sb3_skills/PointMaze40-v0"
# Constructor arguments that the benchmark sets itself: it times decisions and updates, not a whole run
NOT_TAKEN = ("learning_starts", "planner_kwargs")


def algo_settings(name: str) -> tuple[dict[str, Any], Path]:
    """The constructor keywords ``--algo name`` trains SkiMo with on the maze and its skill checkpoint; a
    one-sentence error for an entry that does not plan in skill space."""
    spec = get_algo(name)
    if spec.algo_class is not SkiMo or spec.skill_method != "skimo":
        raise UserError(f"{name} is not SkiMo on its skills; choose an algorithm that plans in skill space.")
    _, kwargs = prepare_hyperparameters(spec, algo_hyperparams(spec, ENV_ID))
    if not kwargs.get("use_planner", True):
        raise UserError(f"{name} acts with its actor and never plans; choose an algorithm that plans.")
    return kwargs, spec.default_skills_path()


class Clock:
    """Process CPU time on CPU with one thread, else wall-clock time (after the GPU's queue has drained)."""

    def __init__(self, device: th.device) -> None:
        self.device = device
        self.cpu_time = device.type == "cpu" and th.get_num_threads() == 1

    def __call__(self) -> float:
        if self.device.type == "cuda":
            th.cuda.synchronize(self.device)
        return time.process_time() if self.cpu_time else time.perf_counter()


def timings(fn: Callable[[], Any], repeats: int, clock: Clock) -> dict[str, list[float]]:
    """Seconds of each of ``repeats`` calls by ``clock`` and by the wall clock."""
    times: dict[str, list[float]] = {"clock": [], "wall": []}
    for _ in range(repeats):
        start, wall = clock(), time.perf_counter()
        fn()
        times["clock"].append(clock() - start)
        times["wall"].append(time.perf_counter() - wall)
    return times


def count_flops(fn: Callable[[], Any]) -> int:
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return counter.get_total_flops()


def product_gflops(rows: int, inputs: int, outputs: int, device: th.device, clock: Clock) -> float:
    """GFLOP/s of the float32 product ``W x + b`` (W: outputs x inputs, x: inputs x rows), as the world model
    computes its layers, over the fastest of 15 timings of about 0.4 GFLOP each (5 for a large product)."""
    weight, x = th.randn(outputs, inputs, device=device), th.randn(inputs, rows, device=device)
    bias, out = th.randn(outputs, 1, device=device), th.empty(outputs, rows, device=device)
    products = max(1, int(2e8 // (rows * inputs * outputs)))

    def run() -> None:
        for _ in range(products):
            th.addmm(bias, weight, x, out=out)

    run()
    fastest = min(timings(run, 15 if rows * inputs * outputs < 1e9 else 5, clock)["clock"])
    return 2 * rows * inputs * outputs * products / fastest / 1e9


def hidden_layer_ceiling(rows: int, width: int, device: th.device, clock: Clock) -> dict[str, float]:
    """The most a planner made of the world model's hidden layers could reach: GFLOP/s of one hidden layer
    ELU(W x + b) (W: width x width, x: width x rows) as the rollout computes it
    (:func:`~sb3_skills.skimo.world_model.linear_elu_`), on its path and on the torch path, beside its product
    alone; the ratio is the share of the layer's time spent multiplying, which no scheduling of the products
    can raise."""
    weight, x = th.randn(width, width, device=device) / width**0.5, th.randn(width, rows, device=device)
    bias, out, scratch = (
        th.randn(width, 1, device=device),
        th.empty(width, rows, device=device),
        th.empty(width, rows, device=device),
    )
    repeats = max(1, int(2e8 // (rows * width * width)))

    def products() -> None:
        for _ in range(repeats):
            th.addmm(bias, weight, x, out=out)

    def hidden_layers() -> None:
        for _ in range(repeats):
            linear_elu_(weight, bias, x, out, scratch)

    def torch_hidden_layers() -> None:
        with native.torch_path():
            hidden_layers()

    products(), hidden_layers(), torch_hidden_layers()
    gflop = 2 * rows * width * width * repeats / 1e9
    product_s = min(timings(products, 15, clock)["clock"])
    layer_s = min(timings(hidden_layers, 15, clock)["clock"])
    torch_layer_s = min(timings(torch_hidden_layers, 15, clock)["clock"])
    return {
        "shape": f"{width}x{width} @ {width}x{rows}",
        "product_gflops": round(gflop / product_s, 1),
        "layer_gflops": round(gflop / layer_s, 1),
        "product_share": round(product_s / layer_s, 3),
        "torch_layer_gflops": round(gflop / torch_layer_s, 1),
    }


def peak_gflops(config: PlannerConfig, device: th.device, clock: Clock) -> dict[str, float]:
    """:func:`product_gflops` of a large square product and of the planner's layer shapes (outputs x inputs,
    at its candidate counts as rows): 128-d h and hidden layers, 10-d skills, and D's and R's first layers
    side by side (256 x 138)."""
    shapes = [(2048, 2048, 2048)] + [
        (rows, inputs, outputs)
        for rows in (config.n_samples, config.n_samples + config.n_policy)
        for inputs, outputs in ((138, 128), (138, 256), (128, 128), (128, 256))
    ]
    return {
        f"{outputs}x{inputs} @ {inputs}x{rows}": round(
            product_gflops(rows, inputs, outputs, device, clock), 1
        )
        for rows, inputs, outputs in shapes
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--skills", default=None, help="skill checkpoint (default: --algo's shipped one)")
    parser.add_argument("--num-threads", "--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--device", default="cpu", help="torch device of the world model and the planner")
    parser.add_argument("--algo", default="skimo", help="whose hyperparameters (default: skimo)")
    parser.add_argument(
        "--planner-kwargs",
        type=json.loads,
        default={},
        help="PlannerConfig fields as JSON, over those of --algo",
    )
    parser.add_argument(
        "--variants",
        nargs="*",
        default=["skimo_authors", "skimo_log_pi"],
        help="algorithms whose planners are measured too (default: skimo_authors skimo_log_pi)",
    )
    parser.add_argument("--decisions", type=int, default=20, help="timed decisions at full settings")
    parser.add_argument(
        "--warmup-steps", type=int, default=2000, help="env steps acting with the actor first"
    )
    parser.add_argument(
        "--train-steps", type=int, default=5000, help="timed env steps of planning and updates"
    )
    parser.add_argument("--out", type=Path, default=None, help="default: benchmarks/planner[_cuda].json")
    args = parser.parse_args()
    device = th.device(args.device)
    if device.type == "cuda" and not th.cuda.is_available():
        raise UserError("--device cuda, but torch sees no GPU here.")
    out = args.out or Path(
        "benchmarks/planner_cuda.json" if device.type == "cuda" else "benchmarks/planner.json"
    )
    configure_torch(args.num_threads)  # as train.py runs
    clock = Clock(device)
    load_before = os.getloadavg()[0]
    hyperparams, shipped_skills = algo_settings(args.algo)
    planner_kwargs = {**hyperparams.get("planner_kwargs", {}), **args.planner_kwargs}
    variants = {
        name: {**algo_settings(name)[0].get("planner_kwargs", {}), **args.planner_kwargs}
        for name in args.variants
    }
    for kwargs in (planner_kwargs, *variants.values()):
        PlannerConfig.from_kwargs(kwargs)  # a one-sentence error for an unknown field, before any work

    skills = load_skills(args.skills or shipped_skills)
    env = SkillEnv(gym.make(ENV_ID), skills)
    # schedule_steps=1: full horizon and final std floor from the first planned decision on
    algo = SkiMo(
        "SkiMoPolicy",
        env,
        skills=skills,
        **{key: value for key, value in hyperparams.items() if key not in NOT_TAKEN},
        learning_starts=10**9,
        planner_kwargs={**planner_kwargs, "schedule_steps": 1},
        device=device,
        seed=0,
    )
    start = clock()
    algo.learn(args.warmup_steps)  # acting with the actor, no updates: the env, decoder and actor cost
    warmup_s_per_step = (clock() - start) / algo.num_timesteps
    algo.learning_starts = algo.num_timesteps  # from here on: planning and updates

    policy = algo.policy
    obs = th.as_tensor(env.reset(seed=0)[0], device=device)[None]
    state: list[np.ndarray | None] = [None]

    def decide() -> None:
        _, state[0] = policy.act(obs, state[0], explore=True)

    def measure(kwargs: dict[str, Any], repeats: int, per_horizon: bool = True) -> dict[str, Any]:
        """Decision cost at full settings and (``per_horizon``) per horizon with the planner settings
        ``kwargs``."""
        full = PlannerConfig.from_kwargs({**kwargs, "schedule_steps": 1})
        policy.planner.config = full
        state[0] = None
        decide()
        times = timings(decide, repeats, clock)
        gflop = count_flops(decide) / 1e9
        by_horizon = {}
        for horizon in range(1, full.horizon + 1 if per_horizon else 1):
            policy.planner.config = PlannerConfig.from_kwargs(
                {**kwargs, "horizon": horizon, "horizon_start": horizon, "schedule_steps": 1}
            )
            state[0] = None
            decide()
            by_horizon[horizon] = 1e3 * float(np.median(timings(decide, 5, clock)["clock"]))
        policy.planner.config = full
        return {
            "ms_per_decision": round(1e3 * float(np.median(times["clock"])), 2),
            "gflop_per_decision": round(gflop, 2),
            "achieved_gflops": round(gflop / min(times["clock"]), 1),
            "achieved_gflop_per_s": round(gflop / float(np.median(times["clock"])), 1),
            "ms_per_decision_by_horizon": {str(h): round(ms, 2) for h, ms in by_horizon.items()},
            "wall_ms_per_decision": round(1e3 * float(np.median(times["wall"])), 2),
        }

    def minutes_per_1m(kwargs: dict[str, Any], by_horizon: dict[str, float], ms_per_update: float) -> float:
        """1M env steps with the schedules of ``kwargs``: a decision per H env steps at the scheduled horizon,
        10 updates per 500 env steps, and the per-step cost of acting without planning (env, decoder,
        actor)."""
        schedule = PlannerConfig.from_kwargs(kwargs)
        decisions = np.arange(0, 1_000_000, skills.config.horizon)
        planning_s = sum(by_horizon[str(schedule.horizon_at(int(step)))] for step in decisions) / 1e3
        updates_s = 1_000_000 / algo.train_every * algo.gradient_steps * ms_per_update / 1e3
        return round((planning_s + updates_s + 1_000_000 * warmup_s_per_step) / 60, 1)

    peak_by_shape = peak_gflops(PlannerConfig.from_kwargs(planner_kwargs), device, clock)
    main_result = measure(planner_kwargs, args.decisions)
    variant_results = {name: measure(kwargs, args.decisions) for name, kwargs in variants.items()}
    with native.torch_path():
        torch_result = measure(planner_kwargs, args.decisions, per_horizon=False)
    # the peak again after the decisions, so that both ends of the run's load are in it
    peak_by_shape = {
        shape: max(rate, again)
        for (shape, rate), again in zip(
            peak_by_shape.items(),
            peak_gflops(PlannerConfig.from_kwargs(planner_kwargs), device, clock).values(),
        )
    }
    peak = max(peak_by_shape.values())
    ceiling = hidden_layer_ceiling(
        PlannerConfig.from_kwargs(planner_kwargs).n_samples,
        policy.world_model.dynamics[0].out_features,
        device,
        clock,
    )
    ceiling["efficiency_ceiling"] = round(ceiling["layer_gflops"] / peak, 3)
    policy.planner.config = full = PlannerConfig.from_kwargs({**planner_kwargs, "schedule_steps": 1})

    algo.train(gradient_steps=1, batch_size=algo.batch_size)
    update_times = timings(lambda: algo.train(gradient_steps=1, batch_size=algo.batch_size), 10, clock)
    ms_per_update = 1e3 * float(np.median(update_times["clock"]))

    start_steps, start, wall = algo.num_timesteps, clock(), time.perf_counter()
    algo.learn(args.train_steps, reset_num_timesteps=False)
    train_steps = algo.num_timesteps - start_steps
    train_env_steps_per_s = train_steps / (clock() - start)
    train_wall_env_steps_per_s = train_steps / (time.perf_counter() - wall)

    for name, result in variant_results.items():
        result["efficiency"] = round(result["achieved_gflops"] / peak, 3)
        result["estimated_minutes_per_1m_env_steps"] = minutes_per_1m(
            variants[name], result["ms_per_decision_by_horizon"], ms_per_update
        )
        result["planner_kwargs"] = variants[name]
    result = {
        "ms_per_decision": main_result["ms_per_decision"],
        "ms_per_update": round(ms_per_update, 2),
        "train_env_steps_per_s": round(train_env_steps_per_s, 1),
        "machine": machine_description() if device.type == "cpu" else th.cuda.get_device_name(device),
        "gflop_per_decision": main_result["gflop_per_decision"],
        "achieved_gflops": main_result["achieved_gflops"],
        "peak_gflops": round(peak, 1),
        "efficiency": round(main_result["achieved_gflops"] / peak, 3),
        "achieved_gflop_per_s": main_result["achieved_gflop_per_s"],
        "peak_gflops_by_shape": peak_by_shape,
        "hidden_layer": ceiling,
        "bias_elu": "native" if device.type == "cpu" and native.active_kernel() is not None else "torch",
        "torch_path": {
            "ms_per_decision": torch_result["ms_per_decision"],
            "achieved_gflops": torch_result["achieved_gflops"],
            "efficiency": round(torch_result["achieved_gflops"] / peak, 3),
            "speedup": round(torch_result["ms_per_decision"] / main_result["ms_per_decision"], 3),
        },
        "ms_per_decision_by_horizon": main_result["ms_per_decision_by_horizon"],
        "estimated_minutes_per_1m_env_steps": minutes_per_1m(
            planner_kwargs, main_result["ms_per_decision_by_horizon"], ms_per_update
        ),
        "warmup_env_steps_per_s": round(1 / warmup_s_per_step, 1),
        "algo": args.algo,
        "planner_kwargs": planner_kwargs,
        "variants": variant_results,
        "wall_clock": {
            "ms_per_decision": main_result["wall_ms_per_decision"],
            "ms_per_update": round(1e3 * float(np.median(update_times["wall"])), 2),
            "train_env_steps_per_s": round(train_wall_env_steps_per_s, 1),
        },
        "settings": {
            "planner": f"{full.iterations} iterations, {full.n_samples} + {full.n_policy} candidates, "
            f"{full.n_elites} elites, horizon {full.horizon}, exploration, warm start",
            "update": f"batch {algo.batch_size} x N = {algo.sequence_length} skills",
            "train_run": f"{args.train_steps} env steps at full horizon after {args.warmup_steps} of warm-up",
            "device": str(device),
            "torch_threads": args.num_threads,
            "clock": "process CPU time" if clock.cpu_time else "wall-clock time",
            "load_average_1min_before_after": [round(load_before, 2), round(os.getloadavg()[0], 2)],
            "skills": str(args.skills or shipped_skills.name),
            "world_model_parameters": sum(p.numel() for p in policy.world_model.parameters()),
        },
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    run_main(main)
