"""Stands for scripts/train.py in tests of the grid on Ray: a run of 1000 env steps at once, without torch.

Takes the grid's flags, leaves the run folder a real run would (config.yml, args.yml, a checkpoint at 500
env steps, evaluations.npz, the final model) and prints the lines the grid reports at. What a new run of
seed S does is ``LOG_FOLDER/outcomes.yml``'s entry for S: ``done`` (the default), ``fail`` (exit 2 after
its checkpoint), ``lost`` (kills its Ray worker after its checkpoint) or ``hang`` (waits after its
checkpoint to be stopped); those that wait write their pid to ``LOG_FOLDER/pids/S``. A resumed run
finishes.
"""

import argparse
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import yaml

EVALUATION_LINE = "Eval num_timesteps="  # as sb3_skills.experiment.callbacks
CHECKPOINT_LINE = "Saving model checkpoint to "


def new_folder(log_folder: Path, algo: str, env: str) -> Path:
    base, prefix = log_folder / algo, env.rpartition(":")[2].replace("/", "-") + "_"
    base.mkdir(parents=True, exist_ok=True)
    numbers = [int(p.name[len(prefix) :]) for p in base.glob(f"{prefix}*") if p.name[len(prefix) :].isdigit()]
    folder = base / f"{prefix}{max(numbers, default=0) + 1}"
    folder.mkdir()
    return folder


def evaluate(folder: Path, steps: list[int]) -> None:
    successes = np.array([[i < 5 for i in range(10)] for _ in steps])
    # Written aside and renamed, as the real callbacks write atomically: the grid reads these as they change.
    np.savez(folder / "evaluations.tmp.npz", timesteps=np.array(steps), results=100.0 * successes,
             ep_lengths=np.full(successes.shape, 500), successes=successes)  # fmt: skip
    os.replace(folder / "evaluations.tmp.npz", folder / "evaluations.npz")
    print(f"{EVALUATION_LINE}{steps[-1]}, episode_reward=50.00 +/- 50.00, success rate 0.50", flush=True)


def checkpoint(folder: Path, steps: int) -> None:
    (folder / f"rl_model_{steps}_steps.zip").write_bytes(b"")
    (folder / "resume.tmp.yml").write_text(
        yaml.safe_dump({"env_steps": steps, "model": f"rl_model_{steps}_steps.zip"})
    )
    os.replace(folder / "resume.tmp.yml", folder / "resume.yml")
    print(f"{CHECKPOINT_LINE}{folder / f'rl_model_{steps}_steps.zip'}", flush=True)


def main() -> None:
    p = argparse.ArgumentParser()
    for flag in ("--algo", "--env", "-f", "--resume", "--eval-freq", "--eval-episodes", "--save-freq"):
        p.add_argument(flag)
    p.add_argument("--seed", type=int)
    p.add_argument("-n", type=int, default=None)
    p.add_argument("-params", nargs="*", default=[])
    args, _ = p.parse_known_args()
    if args.resume is not None:
        folder = Path(args.resume)
        config = yaml.safe_load((folder / "config.yml").read_text())
        if args.n is not None:  # an extension
            (folder / f"{folder.name.rpartition('_')[0]}.zip").unlink(missing_ok=True)
            config["n_timesteps"] = args.n
            (folder / "config.yml").write_text(yaml.safe_dump(config))
    else:
        folder = new_folder(Path(args.f), args.algo, args.env)
        budget = args.n or 1000
        config = {
            "algo": args.algo,
            "env": args.env,
            "seed": args.seed,
            "n_timesteps": budget,
            "hyperparams": {},
        }
        (folder / "config.yml").write_text(yaml.safe_dump(config))
        flags = {"n_timesteps": budget, "eval_freq": int(args.eval_freq),
                 "eval_episodes": int(args.eval_episodes), "save_freq": int(args.save_freq),
                 "hyperparams": args.params}  # fmt: skip
        (folder / "args.yml").write_text(yaml.safe_dump(flags))
        print(f"Log path: {folder}", flush=True)
        outcomes_file = Path(args.f) / "outcomes.yml"
        outcomes = yaml.safe_load(outcomes_file.read_text()) if outcomes_file.is_file() else {}
        outcome = outcomes.get(args.seed, "done")
        if outcome in ("lost", "hang"):
            (Path(args.f) / "pids").mkdir(exist_ok=True)
            (Path(args.f) / "pids" / str(args.seed)).write_text(str(os.getpid()))
        evaluate(folder, [500])
        checkpoint(folder, 500)
        if outcome == "fail":
            print("error: Training stopped: critic_loss became nan at env step 700.", flush=True)
            sys.exit(2)
        if outcome == "lost":
            os.kill(os.getppid(), signal.SIGKILL)  # the Ray worker: the kernel then sends this run SIGTERM
        if outcome in ("lost", "hang"):
            time.sleep(60)
            sys.exit(3)  # not stopped
    evaluate(folder, [500, config["n_timesteps"]])
    (folder / (config["env"].rpartition(":")[2].replace("/", "-") + ".zip")).write_bytes(b"")
    print("Saved the final model", flush=True)


if __name__ == "__main__":
    main()
