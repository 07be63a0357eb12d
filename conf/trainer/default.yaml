_target_: lightning.Trainer
accelerator: auto        # CPU here, GPU where there is one
devices: 1
min_epochs: 1
max_epochs: 300
max_time: null           # e.g. "00:00:14:00" to cap the wall time
gradient_clip_val: 10.0
check_val_every_n_epoch: 1
log_every_n_steps: 10
deterministic: false
enable_progress_bar: true
default_root_dir: ${paths.output_dir}
