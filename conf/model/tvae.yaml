# TVAE, full variant: the decoder sees the given past and z.
_target_: tvae.models.tvae_module.TVAEModule
_convert_: all
latent_dim: 64
encoder_hidden: [512, 128]
decoder_hidden: [512, 128]
decoder_out_hidden: [1024]
conditional_independence: false
lr: 1.0e-3
weight_decay: 0.0
lr_factor: 0.8
lr_patience: 5
lr_min: 1.0e-7
