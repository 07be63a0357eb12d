# `tvae-calibrate ckpt=<checkpoint path> [out=<path>]`: fit a TVAE's latent temperature on the
# validation flights of `data` (give the data it was trained on, e.g. data=real) and write the
# checkpoint with it (default out: <ckpt stem>.calibrated.ckpt beside the input).
# temperature=<τ>: no fit, write τ as given (1.0: the model as trained), with both coverages.
# anchor.enabled=true: first fit the physics anchor (the ball model on the training flights of
# `data`, the blend weights on its validation flights), then τ of the anchored model.
defaults:
  - data: sim
  - paths: default
  - scoring: default
  - anchor: default
  - calibration: default
  - hydra: default
  - _self_

task_name: calibrate
ckpt: null
out: null
temperature: null          # null: fit it
