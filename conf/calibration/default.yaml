# Post-hoc calibration of the TVAE (tvae.calibration): the latent temperature τ (predictions
# draw z = μ + τσε) fitted on the validation flights so that their per-axis ±1σ coverage of a
# future measurement is nominal (68.3 %), pooled over these numbers of given observations.
#   tvae-train ... calibration.enabled=true     # after training, into best.ckpt, before the test
#   tvae-calibrate ckpt=<best.ckpt> [out=<path>] [data=real ...]
enabled: false            # tvae-train: calibrate TVAE models (other kinds are left as they are)
given: [10, 30, 50]       # those the validation flights are long enough for
n_samples: ${n_samples}   # as evaluation draws: the sample covariance's own noise is part of it
seed: 0                   # common random numbers for every τ tried ...
repeats: 8                # ... pooled over this many seeds (a seeded batch shares its draws)
