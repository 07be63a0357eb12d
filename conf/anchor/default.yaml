# Physics anchor of the TVAE (tvae.anchor): after training, the ball model fitted on the
# training flights and the TVAE's weight in the blend of their means fitted on the validation
# flights, at each of these numbers of given observations; written into best.ckpt before the
# calibration, which then fits the temperature of the blend.
#   tvae-train ... anchor.enabled=true
enabled: false            # tvae-train: anchor TVAE models (other kinds are left as they are)
given: [10, 20, 30, 50, 75, 100]  # knots (weights linear in between); those the flights allow
n_samples: ${n_samples}   # samples of the TVAE's mean at each validation forecast
seed: 0
