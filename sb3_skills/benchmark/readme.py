"""The README's results section, made from the committed benchmark JSON files only
(scripts/readme_results.py).

The section sits between the lines ``<!-- results:start -->`` and ``<!-- results:end -->`` of README.md.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from sb3_skills.benchmark.aggregate import BUDGET_SLACK, IMPROVEMENT_PAIRS, RESERVED_KEYS, p_improvement_key
from sb3_skills.benchmark.stages import grid_budgets
from sb3_skills.common.errors import UserError
from sb3_skills.experiment.algos import ALGOS

START, END = "<!-- results:start -->", "<!-- results:end -->"

LABELS = {spec.name: spec.label for spec in ALGOS.values()}
# The paper's values by budget as the JSON keys them
PAPER = {spec.name: {str(budget): text for budget, text in spec.paper.items()} for spec in ALGOS.values()}
RLIABLE_P = "rliable's probability of improvement"
# With fewer seeds on either side, a probability of improvement cannot settle which is ahead; its line says so
MIN_SEEDS_TO_COMPARE = 3
GRID_FILE = "comparison.yml"  # in the benchmarks folder: the runs the table is to be filled with
# The longest a process lives on the machines the grid ran on (a session ends every process it started).
# A longer run finishes only by resuming its checkpoints over several sessions, where the machine keeps its
# folder.
STINT_HOURS = 3.0
LONGER_LIVED = "needs a longer-lived machine"


def _load(bench: Path, name: str) -> dict[str, Any] | None:
    path = bench / name
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise UserError(f"{path} is not valid JSON ({err.msg} at line {err.lineno}).") from None
    return data if isinstance(data, dict) else None


def _steps(budget: str | int) -> str:
    return f"{round(int(budget) / 1e6, 2):g}M"


def _seeds(seeds: list[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``0-2, 5``."""
    parts, seeds = [], sorted(seeds)
    i = 0
    while i < len(seeds):
        j = i
        while j + 1 < len(seeds) and seeds[j + 1] == seeds[j] + 1:
            j += 1
        parts.append(str(seeds[i]) if i == j else f"{seeds[i]}-{seeds[j]}")
        i = j + 1
    return ", ".join(parts)


def _estimate(cell: dict[str, Any]) -> str:
    return f"**{cell['iqm']:.2f}** [{cell['ci_low']:.2f}, {cell['ci_high']:.2f}]"


def _cell(cell: dict[str, Any], paper: str | None) -> str:
    """A table cell: the training episodes' IQM [95% interval] beside the paper's value, which is of the same
    protocol, then the evaluation's, then the seeds."""
    paper_text = f" (paper: {paper})" if paper else ""
    if cell.get("iqm") is None:
        return "-" + paper_text
    training = cell.get("training_episodes") or {}
    train = _estimate(training) if training.get("iqm") is not None else "not recorded"
    n, n_train = cell["n_seeds"], training.get("n_seeds", 0)
    seeds = f"{n} seed{'s' if n != 1 else ''}" + (f" (train.: {n_train})" if 0 < n_train != n else "")
    return f"train. {train}{paper_text}; eval. {_estimate(cell)}; {seeds}"


def success_table(success: dict[str, Any], grid: dict[str, dict[int, int]] | None = None) -> list[str]:
    """The markdown table: per algorithm and budget, the IQM [95% interval] of the training episodes with the
    paper's value and of the evaluations, and the seeds; with the ``grid`` (:func:`grid_budgets`), the cells
    it has still to fill whose runs take longer than a stint say so."""
    found = [key for key in success if key not in RESERVED_KEYS]
    # every algorithm of the grid, in its order, has a row: one not run yet shows as a gap
    algos = list(LABELS) + [a for a in found if a not in LABELS]
    budgets = sorted({budget for algo in algos for budget in success.get(algo, {})}, key=int)
    lines = [
        "| algorithm | " + " | ".join(f"{_steps(b)} env steps" for b in budgets) + " |",
        "|---|" + "---|" * len(budgets),
    ]
    reached = success.get("protocol", {}).get("env_steps_reached", {})
    for algo in algos:
        cells = [_cell(success.get(algo, {}).get(b, {}), PAPER.get(algo, {}).get(b)) for b in budgets]
        # the first budget beyond every run of the algorithm says how far its runs got
        runs = list(reached.get(algo, {}).values())
        if runs:
            beyond = next((i for i, b in enumerate(budgets) if max(runs) < int(b) - BUDGET_SLACK), None)
            if beyond is not None:
                cells[beyond] += f"; {len(runs)} seed{'s' if len(runs) != 1 else ''} reached {_reach(runs)}"
        rate = _env_steps_per_s(success, algo)
        for i, budget in enumerate(budgets):
            to_run = _seeds_to_run(success, grid or {}, algo, int(budget))
            if to_run and rate and int(budget) / rate / 3600 > STINT_HOURS:
                cells[i] += f"; {LONGER_LIVED}"
        lines.append(f"| {LABELS.get(algo, algo)} | " + " | ".join(cells) + " |")
    return lines


def _seeds_to_run(
    success: dict[str, Any], grid: dict[str, dict[int, int]], algo: str, budget: int
) -> list[int]:
    """The seeds the grid runs to ``budget`` or beyond whose runs have not reached it."""
    reached = success.get("protocol", {}).get("env_steps_reached", {}).get(algo, {})
    return [
        seed
        for seed, target in grid.get(algo, {}).items()
        if target >= budget - BUDGET_SLACK and reached.get(str(seed), 0) < budget - BUDGET_SLACK
    ]


def _env_steps_per_s(success: dict[str, Any], algo: str) -> float | None:
    """The median rate of ``algo``'s recorded runs, from their start to as far as they got; None without."""
    wall_clock = success.get("protocol", {}).get("wall_clock_per_run", {}).get(algo, {})
    return wall_clock.get("median_env_steps_per_s")


def _reached_by_seed(reached: dict[str, int], seeds: list[int]) -> str:
    """``seeds 0-2 at 0.5M, seed 3 not run``: how far each run of ``seeds`` got."""
    groups: dict[str, list[int]] = {}
    for seed in seeds:
        steps = reached.get(str(seed))
        groups.setdefault(f"at {_steps(round(steps, -4))}" if steps else "not run", []).append(seed)
    return ", ".join(f"seed{'s' if len(s) > 1 else ''} {_seeds(s)} {at}" for at, s in groups.items())


def remaining_table(success: dict[str, Any], grid: dict[str, dict[int, int]]) -> list[str]:
    """A row per algorithm the grid has runs of still to make: the grid's runs, how far each got, what a run
    costs from the start at the rate its runs went, and whether that fits in one stint."""
    protocol = success.get("protocol", {})
    reached = protocol.get("env_steps_reached", {})
    lines = []
    for algo, targets in grid.items():
        to_run = [s for s in targets if _seeds_to_run(success, grid, algo, targets[s])]
        if not to_run:
            continue
        by_budget: dict[int, list[int]] = {}
        for seed, target in targets.items():
            by_budget.setdefault(target, []).append(seed)
        runs = "; ".join(
            f"seed{'s' if len(s) > 1 else ''} {_seeds(s)} to {_steps(b)}" for b, s in by_budget.items()
        )
        target = max(targets[s] for s in to_run)
        rate = _env_steps_per_s(success, algo)
        if rate is None:
            cost, fits = "not timed yet: no runs", "-"
        else:
            hours = target / rate / 3600  # a run whose folder is gone starts again
            cost = f"about {hours:.1f} h to {_steps(target)} ({rate:g} env steps/s)"
            fits = "yes" if hours <= STINT_HOURS else f"no: {LONGER_LIVED}, or a GPU"
        lines.append(
            f"| {LABELS.get(algo, algo)} | {runs} | {_reached_by_seed(reached.get(algo, {}), to_run)} "
            f"| {cost} | {fits} |"
        )
    if not lines:
        return []
    return [
        f"Still to run (`benchmarks/{GRID_FILE}`): each run from its start, as a run whose folder is gone "
        "starts again, at the median rate of the algorithm's recorded runs (their machines are in the "
        f"protocol); a stint is the {STINT_HOURS:g} h a process has lived on those machines.",
        "",
        f"| algorithm | the grid's runs | recorded so far (runs still to make) | a run from the start | fits "
        f"a {STINT_HOURS:g} h stint |",
        "|---|---|---|---|---|",
        *lines,
    ]


def _reach(env_steps: list[int]) -> str:
    """How far runs got: ``[357_564, 354_691]`` -> ``0.35-0.36M``, one value where all round alike."""
    low, high = (_steps(round(s, -4)) for s in (min(env_steps), max(env_steps)))
    return low if low == high else f"{low[:-1]}-{high}"


def _p_improvement_line(success: dict[str, Any], x: str, y: str, training_episodes: bool) -> list[str]:
    """The sentence of P(x > y) on one protocol at every budget both reached; none where the JSON predates
    the key."""
    key, protocol = (
        p_improvement_key(x, y, training_episodes),
        "training episodes" if training_episodes else "evaluations",
    )
    if key not in success:
        return []
    start = f"Probability that a {LABELS.get(x, x)} run beats a {LABELS.get(y, y)} run on the {protocol}"
    p = success[key]
    if not p:
        return [f"{start} ({RLIABLE_P}): not computed yet, as no budget has runs of both."]
    by_budget = p.get("by_budget", {str(p["budget"]): p})  # older files: the largest budget alone
    at_budgets = []
    for budget, at in sorted(by_budget.items(), key=lambda item: int(item[0])):
        n = at.get("n_seeds", {})
        seeds = f"{n.get(x, '?')} against {n.get(y, '?')} seeds"
        if n and min(n.values()) < MIN_SEEDS_TO_COMPARE:
            seeds += ", too few to settle it"
        interval = f"[{at['ci_low']:.2f}, {at['ci_high']:.2f}]"
        at_budgets.append(f"at {_steps(int(budget))} env steps **{at['value']:.2f}** {interval} ({seeds})")
    return [f"{start} ({RLIABLE_P}): " + "; ".join(at_budgets) + "."]


def protocol_lines(success: dict[str, Any]) -> list[str]:
    protocol = success.get("protocol", {})
    lines = [
        *(
            line
            for x, y in IMPROVEMENT_PAIRS
            for training in (True, False)
            for line in _p_improvement_line(success, x, y, training)
        ),
    ]
    parts = []
    training = protocol.get("training_episodes")
    if training:
        with_them = training.get("seeds", {})
        parts.append(
            f"train.: the fraction of a run's training episodes (the exploring policy) that ended in the "
            f"{training['window_env_steps'] / 1000:g}k env steps up to the budget, the SkiMo paper's "
            "measure (its curve smooths the training episodes' success with an EMA of 0.99 over episodes, "
            "whose reach in env steps depends on how many episodes were logged; a window's does not), from "
            "the runs recorded with their training episodes ("
            + ("; ".join(f"{algo} {_seeds(s)}" for algo, s in with_them.items()) or "none yet")
            + '; "not recorded": the runs\' records predate them)'
        )
    episodes = protocol.get("eval_episodes")
    if episodes is not None:
        every = protocol.get("eval_freq")
        parts.append(
            ("eval.: " if training else "")
            + f"{episodes} deterministic evaluation episodes"
            + (f" every {every / 1000:g}k env steps" if isinstance(every, (int, float)) else "")
            + " (a run's success at a budget is its evaluation at, or last before, the budget; "
            "a run counts only "
            "at the budgets it has reached)"
        )
    if protocol.get("interval"):
        parts.append(
            f"IQM over seeds with {protocol['interval']}"
            + (f", {protocol['bootstrap_reps']} resamples" if "bootstrap_reps" in protocol else "")
        )
    seeds = protocol.get("seeds", {})
    reached = protocol.get("env_steps_reached", {})
    if seeds:
        parts.append(
            "seeds: "
            + "; ".join(
                f"{algo} {_seeds(s)}"
                + (f" (up to {_steps(max(reached[algo].values()))})" if reached.get(algo) else "")
                for algo, s in seeds.items()
            )
        )
    if protocol.get("machine"):
        parts.append(f"machine: {protocol['machine']}")
    wall = protocol.get("wall_clock_per_run", {})
    if wall:
        parts.append(
            "wall-clock per run (median of the runs that got furthest): "
            + "; ".join(
                f"{algo} {w['median_hours']:g} h for {_steps(w['median_env_steps'])} env steps "
                f"({w['median_env_steps_per_s']:g} env steps/s)"
                for algo, w in wall.items()
            )
        )
    if parts:
        lines.append("Protocol: " + "; ".join(parts) + ".")
    return lines


def speed_lines(bench: Path) -> list[str]:
    """A bullet per speed or cost number found in the benchmark files."""
    lines = []
    env = _load(bench, "env_throughput.json") or {}
    if "pointmaze40_steps_per_s" in env:
        line = f"- maze env: {env['pointmaze40_steps_per_s'] / 1000:.1f}k env steps/s"
        if "skillenv_steps_per_s" in env:
            rate = env["skillenv_steps_per_s"] / 1000
            line += f"; through SkillEnv (skill decoder every step): {rate:.1f}k env steps/s"
        lines.append(line + " (`benchmarks/env_throughput.json`)")
    planner = _load(bench, "planner.json") or {}
    if "ms_per_decision" in planner:
        line = f"- SkiMo planning: {planner['ms_per_decision']:.3g} ms per decision at full settings"
        if "ms_per_update" in planner:
            line += f"; one update: {planner['ms_per_update']:.3g} ms"
        if "train_env_steps_per_s" in planner:
            line += f"; training at full horizon: {planner['train_env_steps_per_s']:.3g} env steps/s"
        if "estimated_minutes_per_1m_env_steps" in planner:
            line += f" (about {planner['estimated_minutes_per_1m_env_steps'] / 60:.1f} h per 1M env steps)"
        lines.append(line + " (`benchmarks/planner.json`)")
    skills = _load(bench, "skills.json") or {}
    pretrain = [
        f"{LABELS.get(k, k)}: {v['pretrain_minutes']:.0f} min for {v['pretrain_steps'] / 1000:g}k steps"
        for k, v in skills.items()
        if isinstance(v, dict) and None not in (v.get("pretrain_minutes"), v.get("pretrain_steps"))
    ]
    if pretrain:
        lines.append(f"- skill pretraining: {'; '.join(pretrain)} (`benchmarks/skills.json`)")
    success = _load(bench, "maze_success.json") or {}
    wall = success.get("protocol", {}).get("wall_clock_per_run", {})
    if wall:
        rates = ", ".join(f"{LABELS.get(a, a)} {w['median_env_steps_per_s']:g}" for a, w in wall.items())
        lines.append(f"- training env steps/s, median over the benchmark's runs that got furthest: {rates}")
    memory = _load(bench, "memory.json") or {}
    if "peak_rss_mib" in memory:
        lines.append(
            f"- peak memory (RSS) of a SkiMo run with a full replay buffer: {memory['peak_rss_mib']:.0f} MiB"
        )
    end_to_end = _load(bench, "end_to_end.json") or {}
    if end_to_end.get("minutes") is not None:
        lines.append(
            f"- from a fresh install to a trained SkiMo agent (its first evaluation with success >= "
            f"{end_to_end['success_threshold']:g}): {end_to_end['minutes']:.0f} min (install "
            f"{end_to_end['install_minutes']:.0f} min, then {end_to_end['train_minutes']:.0f} min of the "
            "main job "
            f"to {end_to_end['trained_at_env_steps'] / 1e3:.0f}k env steps; `benchmarks/end_to_end.json`)"
        )
    elif end_to_end:
        last = end_to_end["evaluations"][-1] if end_to_end["evaluations"] else {"env_steps": 0}
        lines.append(
            f"- from a fresh install to a trained SkiMo agent: not reached; no evaluation up to "
            f"{last['env_steps'] / 1e3:.0f}k env steps had success >= {end_to_end['success_threshold']:g} "
            f"(`benchmarks/end_to_end.json`)"
        )
    return lines


def render(bench: Path) -> str:
    """The text between the markers (without them)."""
    lines = [
        "<!-- generated by scripts/readme_results.py from benchmarks/*.json: edit those, not this -->",
        "",
        "### Success rate on `sb3_skills/PointMaze40-v0`",
        "",
    ]
    success = _load(bench, "maze_success.json")
    grid = grid_budgets(bench / GRID_FILE) if (bench / GRID_FILE).is_file() else {}
    reached = (success or {}).get("protocol", {}).get("env_steps_reached", {})
    if any(not isinstance(by_seed, dict) for by_seed in reached.values()):
        raise UserError(
            f"{bench / 'maze_success.json'} predates the env steps each seed reached; run "
            "scripts/aggregate.py again."
        )
    if success is None:
        lines.append(
            "No benchmark grid has been aggregated yet (`scripts/benchmark.py`, then `scripts/aggregate.py`)."
        )
    else:
        lines += [
            (
                "Interquartile mean of the success rate over seeds, with its 95% stratified-bootstrap "
                "interval, at each budget of env steps, on two protocols: *train.*, the success of the "
                "training episodes, which is what the SkiMo paper plots, so its value stands beside this "
                "one; and *eval.*, deterministic evaluations (see the protocol below; "
                "`benchmarks/maze_success.json`; curves: `benchmarks/maze_sample_efficiency.png`)."
            ),
            "",
            *success_table(success, grid),
            "",
            *protocol_lines(success),
        ]
        remaining = remaining_table(success, grid)
        if remaining:
            lines += ["", *remaining]
    speed = speed_lines(bench)
    if speed:
        lines += ["", "### Speed and cost", "", *speed]
    return "\n".join(lines) + "\n"


def replace_section(readme: str, section: str) -> str:
    """``readme`` with the text between the markers replaced by ``section``."""
    start, end = readme.find(START), readme.find(END)
    if start < 0 or end < 0 or end < start:
        raise UserError(f"README.md has no {START} ... {END} pair of lines to put the results between.")
    head = readme[: start + len(START)]
    return f"{head}\n{section}{readme[end:]}"
