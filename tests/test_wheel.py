"""The built wheel works outside the checkout: configs and skill checkpoints ship inside the package."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]


def _copy_tracked_files(target: Path) -> None:
    """The repository's tracked files (a build writes build/ and egg-info into its source folder)."""
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=False)
    names = [n for n in listed.stdout.decode().split("\0") if n] if listed.returncode == 0 else []
    if not names:  # not a git checkout: the package and the build files are enough
        names = ["pyproject.toml", "README.md"]
        names += [str(p.relative_to(REPO)) for p in (REPO / "sb3_skills").rglob("*") if p.is_file()]
    for name in names:
        if (REPO / name).is_file() and not name.startswith(("benchmarks/", "tests/")):
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, target / name)


def test_the_wheel_trains_outside_the_checkout(tmp_path):
    source, wheels, work = tmp_path / "source", tmp_path / "wheels", tmp_path / "work"
    for folder in (source, wheels, work):
        folder.mkdir()
    _copy_tracked_files(source)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--quiet"]
    subprocess.run([*pip, "wheel", "--no-deps", "-w", str(wheels), str(source)], check=True, timeout=300)
    (wheel,) = wheels.glob("sb3_skills-*.whl")

    # A fresh environment that sees this one's dependencies but not its editable install of the checkout:
    # a .pth line adds the directory only, so the editable finder's own .pth there is not run.
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    fresh_site = Path(
        subprocess.run(
            [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True, text=True, check=True,
        ).stdout.strip()
    )  # fmt: skip
    (fresh_site / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run(
        [*pip, "--python", str(python), "install", "--no-deps", str(wheel)], check=True, timeout=300
    )

    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    where = subprocess.run(
        [python, "-c", "import sb3_skills; print(sb3_skills.__file__)"],
        cwd=work, env=env, capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    assert Path(where.strip()).is_relative_to(venv), where
    kernel = subprocess.run(
        [python, "-c", "from sb3_skills.skimo import native; "
         "print(native.SOURCE.is_file(), native.bias_elu_kernel() is not None)"],
        cwd=work, env={**env, "SB3_SKILLS_CACHE": str(tmp_path / "cache")}, capture_output=True, text=True,
        check=True,
    ).stdout.split()  # fmt: skip
    assert kernel == ["True", str(shutil.which("cc") is not None)]  # the kernel's source is in the wheel
    argv = ["--algo", "spirl", "-n", "2000", "--seed", "0", "-f", "logs", "--eval-freq", "1000"]
    argv += ["--eval-episodes", "1", "--verbose", "0"]
    subprocess.run(
        [python, "-m", "sb3_skills.experiment.train", *argv], cwd=work, env=env, check=True, timeout=600
    )
    run = work / "logs" / "spirl" / "sb3_skills-PointMaze40-v0_1"
    config = yaml.safe_load((run / "config.yml").read_text())
    assert config["hyperparams"]["target_kl"] == 1.0  # read from the spirl.yml inside the installed package
    assert Path(config["skills"]).is_relative_to(venv)
    assert (run / "sb3_skills-PointMaze40-v0.zip").is_file()
