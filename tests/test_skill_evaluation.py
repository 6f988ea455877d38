"""Skill evaluation: coverage, reconstruction and latent-rollout errors, and scripts/evaluate_skills.py."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from sb3_skills.data import collect_dataset
from sb3_skills.data.windows import WindowSampler
from sb3_skills.skills import save_skills
from sb3_skills.skills.evaluation import action_reconstruction_mse, coverage, latent_rollout_position_error
from sb3_skills.skills.model import SkillConfig, SkillModel
from sb3_skills.skills.pretrain import pretrain
from tests.conftest import script_env
from tests.test_skills import point_episodes

REPO = Path(__file__).resolve().parents[1]


def test_coverage_counts_free_cells_visited():
    walls = np.array([[c == "#" for c in r] for r in ["#####", "#...#", "#.#.#", "#...#", "#####"]])
    assert coverage(walls, [np.array([[1.0, 1.0], [1.2, 2.4], [0.9, 3.1]])]) == 3 / 8
    assert coverage(walls, [np.array([[1.0, 1.0]]), np.array([[3.0, 3.0], [1.0, 1.1]])]) == 2 / 8


def test_training_lowers_reconstruction_and_rollout_errors(tmp_path):
    sampler = WindowSampler(*point_episodes(40, 60, seed=0), val_fraction=0.25)
    config = SkillConfig(
        obs_dim=4,
        action_dim=2,
        method="skimo",
        horizon=4,
        latent_dim=4,
        n_skills=10,
        hidden_dim=32,
        n_layers=2,
        state_dim=16,
    )
    model = SkillModel(config)
    model.set_normalizer(*sampler.state_statistics())
    before_mse = action_reconstruction_mse(model, sampler, n_windows=256)
    before = latent_rollout_position_error(model, sampler, n_windows=256)
    pretrain(
        model,
        sampler,
        tmp_path / "m.safetensors",
        steps=300,
        batch_size=32,
        progress_bar=False,
        eval_freq=300,
        n_eval_windows=64,
    )
    after = latent_rollout_position_error(model, sampler, n_windows=256)
    assert set(after) == {"1", "5", "10"}
    assert action_reconstruction_mse(model, sampler, n_windows=256) < 0.5 * before_mse
    assert after["1"] < 0.5 * before["1"]


def test_evaluate_skills_script_writes_json_and_picture(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    collect_dataset("test/eval-v0", n_episodes=8, seed=0, progress=False)
    model = SkillModel(
        SkillConfig(obs_dim=4, action_dim=2, method="skimo", hidden_dim=16, n_layers=1, state_dim=8)
    )
    model.set_normalizer(np.array([20.0, 20.0, 0.0, 0.0]), np.array([10.0, 10.0, 2.0, 2.0]))
    save_skills(model, tmp_path / "skimo.safetensors", {"pretrain_steps": 0})
    result = subprocess.run(
        [
            sys.executable,
            str(REPO / "scripts" / "evaluate_skills.py"),
            "--skills",
            str(tmp_path / "skimo.safetensors"),
            "--dataset",
            "test/eval-v0",
            "--out-dir",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
        env=script_env(),
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    entry = json.loads((tmp_path / "out" / "skills.json").read_text())["skimo"]
    assert set(entry) >= {
        "action_mse",
        "state_error_after_skills",
        "prior_coverage",
        "pretrain_steps",
        "pretrain_minutes",
        "iterations_per_s",
    }
    assert 0 < entry["prior_coverage"] <= 1 and entry["pretrain_steps"] == 0
    assert entry["prior_median_displacement_cells"] > 0 and entry["data_median_displacement_cells"] > 0
    assert (tmp_path / "out" / "prior_rollouts_skimo.png").stat().st_size > 10_000


def test_the_readme_table_of_skills_is_skills_json():
    """Every model in benchmarks/skills.json has its README row, with the JSON's numbers as the README rounds
    them (steps, action MSE, latent rollout error after 1 / 5 / 10 skills, prior coverage)."""
    skills = json.loads((REPO / "benchmarks" / "skills.json").read_text())
    readme = (REPO / "README.md").read_text()
    for name, entry in skills.items():
        errors = entry.get("state_error_after_skills")
        rollout = " / ".join(f"{errors[k]:.2f}" for k in ("1", "5", "10")) if errors else "-"
        cells = f"| {entry['action_mse']:.3f} | {rollout} | {entry['prior_coverage']:.1%} |"
        rows = [line for line in readme.splitlines() if line.startswith("|") and line.endswith(cells)]
        assert len(rows) == 1, f"README: {len(rows)} rows end {cells!r} (the {name} entry of skills.json)"
        steps, minutes = f"| {entry['pretrain_steps'] // 1000}k ", f" | {entry['pretrain_minutes']:.1f} "
        assert steps in rows[0] and minutes in rows[0], (name, rows[0])
