# The Optuna sweeper as tvae uses it (the sweep files in sweeps/ select it).
defaults:
  - optuna
  - override sampler: tvae_tpe

direction: minimize
# one study database for all named sweeps; any Optuna storage URL by override, e.g.
#   hydra.sweeper.storage=postgresql://user:pw@host/db   (many machines on one study)
storage: sqlite:///${tvae_root:}/sweeps/optuna.db
n_trials: 20
n_jobs: 1
# The plugin's own check counts failures per batch of n_jobs trials, so it is off here: a
# failing trial is marked failed and the sweep goes on until more than sweep_max_failure_rate
# (train.yaml) of n_trials have failed, when tvae-train stops the sweep itself.
max_failure_rate: 1.0
