# TPE with only the arguments current Optuna accepts (the plugin's own tpe config passes
# deprecated ones). Give concurrent workers different seeds: hydra.sweeper.sampler.seed=...
_target_: optuna.samplers.TPESampler
seed: 1234
n_startup_trials: 5
