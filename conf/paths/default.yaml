# root of the checkout ($TVAE_ROOT overrides): mlruns/, outputs/ and multirun/ live there
root_dir: ${tvae_root:}
output_dir: ${hydra:runtime.output_dir}
# the MLflow tracking store of training and evaluation (any MLflow tracking URI works)
mlflow_uri: sqlite:///${paths.root_dir}/mlruns/mlflow.db
# the Optuna storage of the named sweeps (any Optuna storage URL; PostgreSQL for many machines)
optuna_storage: sqlite:///${paths.root_dir}/sweeps/optuna.db
