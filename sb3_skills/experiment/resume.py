"""``train.py --resume RUN_FOLDER [-n N]``: a killed run continued from its last checkpoint, with its own
flags and counters, or a run (finished or not) extended to a larger budget."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from sb3_skills.common.errors import UserError
from sb3_skills.experiment.run_folder import (
    ARGS_FILE,
    CONFIG_FILE,
    RESUME_FILE,
    final_model_path,
    read_resume_state,
    read_yaml,
    write_yaml,
)

# Flags that a resumed run takes from its command line; every other one comes from the run's args.yml
RUNTIME_FLAGS = ("device", "num_threads", "progress", "verbose")
# Flags that a resumed run may change, and otherwise keeps: they decide how often it is saved, not what it
# measures
OPTIONAL_RUNTIME_FLAGS = ("save_freq",)


def check_run_folder(run_dir: Path) -> Path:
    """``run_dir``, unless it is no run folder (without config.yml and args.yml): a one-sentence error."""
    if not (run_dir / CONFIG_FILE).is_file() or not (run_dir / ARGS_FILE).is_file():
        raise UserError(f"{run_dir} is not a run folder (it has no config.yml and args.yml).")
    return run_dir


def resumed_args(
    args: argparse.Namespace, defaults: dict[str, Any]
) -> tuple[argparse.Namespace, dict[str, Any]]:
    """The saved flags of the run ``args.resume``, with this command's runtime flags, and its resume state;
    ``defaults`` are train.py's flag defaults, which a resumed run's command line must keep.

    ``--save-freq`` may differ from the run's: checkpoints do not change what it measures. ``-n N`` beyond the
    run's budget extends it (a finished run too, from its final checkpoint): the run's
    config.yml and args.yml then say N, and a finished run's final model is removed, to be written at N.
    """
    run_dir = check_run_folder(Path(args.resume))
    not_own = (*RUNTIME_FLAGS, *OPTIONAL_RUNTIME_FLAGS, "resume", "n_timesteps")
    own = [k for k in vars(args) if k not in not_own]
    given = sorted(k for k in own if getattr(args, k) != defaults[k])
    if given:
        flags = ", ".join("--" + k.replace("_", "-") for k in given)
        raise UserError(f"--resume continues a run with its own flags, so drop {flags}.")
    resume_file = run_dir / RESUME_FILE
    config, saved = read_yaml(run_dir / CONFIG_FILE), read_yaml(run_dir / ARGS_FILE)
    state = read_resume_state(run_dir)
    try:
        if resume_file.is_file() and state is None:
            raise ValueError(f"{RESUME_FILE} holds no checkpoint")
        final = final_model_path(run_dir, config["env"])
        budget = int(config.get("n_timesteps") or saved["n_timesteps"])
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        reason = " ".join(str(err).split())
        raise UserError(
            f"The run folder {run_dir} has an unreadable config.yml, args.yml or {RESUME_FILE} ({reason})."
        ) from None
    extend_to = args.n_timesteps
    if extend_to is not None and extend_to < budget:
        raise UserError(
            f"-n {extend_to} is below the budget of the run {run_dir} ({budget} env steps); with --resume, "
            f"-n can only extend a run."
        )
    extending = extend_to is not None and extend_to > budget
    if final.is_file() and not extending:
        raise UserError(
            f"The run {run_dir} has finished (it has {final.name}); extend it with --resume {run_dir} -n N "
            f"(N > {budget}), or start a new one with -i {final}."
        )
    if state is None and final.is_file():
        raise UserError(
            f"The run {run_dir} cannot be extended: it ran without --save-freq, so it has no final "
            f"checkpoint; start a new run with -i {final}."
        )
    if state is None:
        raise UserError(
            f"The run {run_dir} has no checkpoint to resume from (it ran without --save-freq, or was killed "
            f"before its first one)."
        )
    for key in ("model", "replay_buffer"):
        if state.get(key) is not None and not (run_dir / state[key]).is_file():
            raise UserError(f"The checkpoint file {run_dir / state[key]} named by {resume_file} is missing.")
    if final.is_file() and state["env_steps"] < budget:
        raise UserError(
            f"The run {run_dir} cannot be extended: its last checkpoint, of {state['env_steps']} env steps, "
            f"is before its end at {budget}, so the steps between would be lost; start a new run with "
            f"-i {final}."
        )
    if extending:
        # in this order, so that a kill in between leaves a run that resumes to the old or the new budget;
        # config.yml's budget is the run's, and args.yml follows it on the next resume if a kill came between
        final.unlink(missing_ok=True)
        write_yaml(run_dir / CONFIG_FILE, {**config, "n_timesteps": extend_to})
        budget = extend_to
    if saved.get("n_timesteps") != budget:
        write_yaml(run_dir / ARGS_FILE, {**saved, "n_timesteps": budget})
    flags = {**defaults, **saved, **{k: getattr(args, k) for k in RUNTIME_FLAGS}}
    flags.update({k: getattr(args, k) for k in OPTIONAL_RUNTIME_FLAGS if getattr(args, k) != defaults[k]})
    flags.update(resume=str(run_dir), seed=config["seed"], n_timesteps=budget)
    return argparse.Namespace(**flags), state
