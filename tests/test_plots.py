"""Learning-curve plots of run folders."""

import numpy as np
import pytest

from sb3_skills.benchmark.curves import load_eval_curve, plot_eval_curves
from sb3_skills.common.errors import UserError


def test_curve_of_a_run_folder(tmp_path):
    run = tmp_path / "spirl" / "env_1"
    run.mkdir(parents=True)
    (run / "config.yml").write_text("algo: spirl\nseed: 3\n")
    successes = np.array([[0, 0, 0, 0], [1, 0, 0, 1], [1, 1, 1, 0]], dtype=bool)
    np.savez(
        run / "evaluations.npz",
        timesteps=np.array([10, 20, 30]),
        results=100.0 * successes,
        ep_lengths=np.full((3, 4), 5),
        successes=successes,
    )
    curve = load_eval_curve(run)
    assert curve.label == "spirl seed 3"
    assert np.allclose(curve.success_rate, [0, 0.5, 0.75]) and np.allclose(curve.mean_return, [0, 50, 75])
    plot_eval_curves([curve], tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 5000
    with pytest.raises(UserError, match="no evaluations.npz"):
        load_eval_curve(tmp_path)
    whole = (run / "evaluations.npz").read_bytes()
    (run / "evaluations.npz").write_bytes(whole[: len(whole) // 2])
    with pytest.raises(UserError, match="evaluations.npz is truncated or corrupt"):
        load_eval_curve(run)
