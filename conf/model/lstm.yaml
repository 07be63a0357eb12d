# LSTM baseline: teacher-forced next-step training, recursive prediction.
_target_: tvae.models.lstm_module.LSTMModule
_convert_: all
hidden_size: 128
num_layers: 1
lr: 3.0e-3
weight_decay: 0.0
lr_factor: 0.8
lr_patience: 5
lr_min: 1.0e-7
