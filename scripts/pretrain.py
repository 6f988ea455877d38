"""Pretrains a skill model (SPiRL's, or SkiMo's with its skill dynamics) on an offline Minari dataset.

python scripts/pretrain.py --method skimo                    # -> pretrained/skimo.safetensors
python scripts/pretrain.py --method skimo --no-joint         # the "w/o joint training" ablation
python scripts/pretrain.py --method spirl --out sb3_skills/skills/pretrained/spirl.safetensors
python scripts/pretrain.py --method skimo --steps 40000 --resume   # continue an interrupted run
tensorboard --logdir logs/pretrain
"""

from __future__ import annotations

import argparse
from pathlib import Path

from stable_baselines3.common.utils import set_random_seed

from sb3_skills.data import DEFAULT_DATASET_ID, load_dataset_sampler
from sb3_skills.experiment.cli import add_num_threads_argument, configure_torch, run_main
from sb3_skills.skills.checkpoint import resolve_device
from sb3_skills.skills.model import SkillConfig, SkillModel
from sb3_skills.skills.pretrain import pretrain

DEFAULT_BATCH_SIZE = {"spirl": 256, "skimo": 64}  # windows of H actions for spirl, of N * H for skimo


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--method", choices=["spirl", "skimo"], default="skimo")
    parser.add_argument(
        "--no-joint",
        action="store_true",
        help="skimo ablation: no gradient from the dynamics loss into z, separate skill and model optimisers",
    )
    parser.add_argument("--dataset", default=DEFAULT_DATASET_ID, help="local Minari dataset id")
    parser.add_argument(
        "--steps", type=int, default=50_000, help="gradient steps in total (a resume counts earlier ones)"
    )
    parser.add_argument(
        "--batch-size", type=int, help="windows per batch (default: 256 for spirl, 64 for skimo)"
    )
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate")
    parser.add_argument("--seed", type=int, default=0, help="seeds the networks and the window sampling")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto")
    add_num_threads_argument(parser)
    parser.add_argument(
        "--out", type=Path, help="checkpoint (default: pretrained/METHOD[_no_joint].safetensors)"
    )
    parser.add_argument(
        "--log-dir", type=Path, help="TensorBoard and CSV logs (default: logs/pretrain/<name of --out>)"
    )
    parser.add_argument("--horizon", type=int, default=10, help="H, low-level steps per skill")
    parser.add_argument("--latent-dim", type=int, default=10, help="size of the skill latent z")
    parser.add_argument("--n-skills", type=int, help="N, skills per training window (skimo only; default 10)")
    parser.add_argument("--hidden-dim", type=int, default=128, help="units per hidden layer")
    parser.add_argument("--eval-freq", type=int, default=1000, help="validate every this many steps")
    parser.add_argument("--save-freq", type=int, default=5000, help="checkpoint every this many steps")
    parser.add_argument(
        "--log-interval", type=int, default=100, help="log training losses every this many steps"
    )
    parser.add_argument("--resume", action="store_true", help="continue from the resume state next to --out")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = parser.parse_args()

    configure_torch(args.num_threads)
    device = resolve_device(args.device)
    name = args.method + ("_no_joint" if args.no_joint else "")
    out = args.out or Path("pretrained") / f"{name}.safetensors"
    log_dir = args.log_dir or Path("logs") / "pretrain" / out.stem
    sampler = load_dataset_sampler(args.dataset)

    set_random_seed(args.seed)
    config = SkillConfig(
        obs_dim=sampler.obs_dim,
        action_dim=sampler.action_dim,
        method=args.method,
        joint=not args.no_joint,
        horizon=args.horizon,
        latent_dim=args.latent_dim,
        n_skills=args.n_skills,
        hidden_dim=args.hidden_dim,
    )
    model = pretrain(
        SkillModel(config).to(device),
        sampler,
        out,
        steps=args.steps,
        batch_size=args.batch_size or DEFAULT_BATCH_SIZE[args.method],
        lr=args.lr,
        seed=args.seed,
        log_dir=log_dir,
        log_interval=args.log_interval,
        eval_freq=args.eval_freq,
        save_freq=args.save_freq,
        resume=args.resume,
        dataset_id=args.dataset,
        progress_bar=not args.no_progress,
    )
    info = model.metadata
    print(
        f"{out}: {name} skills after {info['pretrain_steps']} steps, {info['pretrain_minutes']:.1f} min "
        f"({info['iterations_per_s']:.1f} it/s); logs in {log_dir}"
    )


if __name__ == "__main__":
    run_main(main)
