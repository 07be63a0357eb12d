# root of the checkout ($TVAE_ROOT overrides): mlruns/, outputs/ and multirun/ live there
root_dir: ${tvae_root:}
output_dir: ${hydra:runtime.output_dir}
