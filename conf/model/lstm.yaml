# LSTM baseline: teacher-forced next-step training, recursive prediction.
defaults:
  - _self_
  # the network sizes of the chosen debug mode, where it has some (conf/debug/nets/tiny_lstm.yaml)
  - optional /debug/nets@config: ${debug}_lstm
_target_: tvae.models.ForecastModule
_convert_: all
kind: lstm
config:                   # tvae.nets.lstm.LSTMConfig
  hidden_size: 64         # the paper's size
  num_layers: 1
  difference_input: true  # each step also sees its input's difference from the previous one
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 3.0e-3
  weight_decay: 0.0
scheduler:
  _target_: torch.optim.lr_scheduler.ReduceLROnPlateau
  _partial_: true
  factor: 0.8
  patience: 5
  min_lr: 1.0e-7
val_given: ${n_given}
# fine-tuning: start from a trained model of the same kind, grid and sizes (a checkpoint path
# or an MLflow run id in tracking_uri); refit_scaling: standardise with this data's statistics
# instead of the checkpoint's (tvae.finetune)
init_from: null
refit_scaling: false
tracking_uri: ${paths.mlflow_uri}
