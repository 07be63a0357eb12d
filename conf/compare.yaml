# `tvae-compare models.<name>=<ckpt or run id> ...` or `experiment_tag=<tag>`: several models
# on the same test flights; one markdown table and figures with all models on the same axes.
defaults:
  - eval
  - _self_

task_name: compare
models: {}
experiment_tag: null        # add the newest finished run per model tagged experiment=<tag>
# robustness table: (dropped fraction, outlier fraction) of the given observations, e.g.
#   robustness=[[0,0],[0.1,0],[0.3,0],[0,0.01],[0,0.05]]
robustness: null
