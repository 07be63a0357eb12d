model_checkpoint:
  _target_: tvae.checkpointing.BestAndLastCheckpoint  # last.ckpt: every epoch
  dirpath: ${paths.output_dir}/checkpoints
  filename: "best"
  monitor: val/loss
  mode: min
  save_last: true
  save_top_k: 1
  auto_insert_metric_name: false
early_stopping:
  _target_: lightning.pytorch.callbacks.EarlyStopping
  monitor: ${callbacks.model_checkpoint.monitor}
  mode: ${callbacks.model_checkpoint.mode}
  patience: 20
  check_finite: true
