# The comparison in the README's results: every algorithm on the maze, in the order that leaves the most
# valuable cells filled wherever the grid stops. Resume it at every start with the same command:
#   python scripts/benchmark.py --grid benchmarks/comparison.yml -f ~/sb3-skills-runs
# then commit benchmarks/runs/ (the run records) as they grow. Runs with committed records that reach their
# budget are skipped, except those recorded before the training episodes were kept (the grid runs them again).

# SkiMo against SkiMo with its authors' settings, 3 seeds each to 0.5M, a seed of both at a time: the
# evidence for skimo.yml's deviations from that code (docs/deviations.md)
- {algos: [skimo, skimo_authors], seeds: [0], n_timesteps: 500000}
- {algos: [skimo, skimo_authors], seeds: [1], n_timesteps: 500000}
- {algos: [skimo, skimo_authors], seeds: [2], n_timesteps: 500000}
# SkiMo with log pi in the plan's score (skimo's score until SkiMo's code's, R and Q alone, was measured not
# to fail without it; a third more planning FLOPs), 3 seeds to 0.5M against skimo's: the evidence for that
# decision. (SkiMo on the 70k-step skill model, skimo_long, was decided at 0.35M, where its run folders were
# lost: below the skimo of then at every budget it reached; docs/deviations.md)
- {algos: [skimo_log_pi], seeds: 3, n_timesteps: 500000}
# SPiRL's and SkillSAC's records predate the training episodes: run again (about 4 h of a core in all, in
# runs of 0.3-0.7 h), on the core the 0.5M comparison leaves free while its last run ends
- {algos: [spirl], seeds: 5, n_timesteps: 2000000}
- {algos: [skill_sac], seeds: 3, n_timesteps: 1000000}
# SkiMo's five seeds to 1M, the ablations and the baselines, and the authors' settings to 1M, where the paper
# reports 0.57 for them (one wave: different runs)
- {algos: [skimo], seeds: 5, n_timesteps: 1000000}
- {algos: [skimo_no_cem, skimo_no_joint, sac, skimo_authors], seeds: 3, n_timesteps: 1000000}
# Flat TD-MPC plans at every env step (about 76 ms a decision at SkiMo's sizes on the 2-core reference
# machine, so about 4.5 h per 200k env steps): the largest budget this machine affords for three seeds.
- {algos: [tdmpc], seeds: 3, n_timesteps: 200000}
# SkiMo's seeds extended to the paper's last budget
- {algos: [skimo], seeds: 5, n_timesteps: 1500000}
