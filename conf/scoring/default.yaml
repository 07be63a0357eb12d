# @package _global_
# How forecasts are scored everywhere: validation (val/err_*), the logged prediction figure and
# tvae-eval / tvae-compare all give the models n_given observations; the figure and evaluation
# draw n_samples samples (validation's mean errors, every epoch, draw 16: VAL_SAMPLES).
n_given: 30
n_samples: 30
