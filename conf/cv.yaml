# `tvae-cv experiment=real_mpi model=tvae eval.folds=5`: k-fold cross-validation over recorded
# flights. Any training config (data=real, model, experiment, trainer, ...) is trained k times,
# each time on the flights outside one fold, and scored on that fold as tvae-eval would; the
# results (results.json, table.md, figures) pool every flight, with bootstrap intervals.
defaults:
  - train
  - _self_

task_name: cv
test: false                 # each fold is scored below (on its own test flights)
eval:
  folds: 5
  seed: 0                   # which flights go to which fold; the scoring's sampling seed
  name: null                # the model's name in tables: null = tags.variant, else its kind
  given: null               # for the error-vs-given curve; null = 5, 10, 15, ... < horizon
  latency_calls: 50
  bootstrap:
    level: 0.9
    resamples: 2000        # at least 100
  log_to_mlflow: true       # the pooled metrics and files into one "cv" run
