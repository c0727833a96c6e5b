# strm tune's default search space: the parameters the paper searched, and the options added since.
# Each parameter is one of
#   {loguniform: [low, high]}  {uniform: [low, high]}  {quniform: [low, high, step]}
#   {randint: [low, high]} (both ends included)  {choice: [a, b, ...]}  or a fixed value.
# Names are `strm train` fields (lr, window_mode, augment, ...) or model fields (STRMConfig: seq_len,
# frame_interval_s, latent_dim, d_model, n_head, n_layer, dropout, ...). The latent map and the tracker
# are not searched here: `strm export` picks them on the validation drive by measurement.
base:
  preset: medium        # what every trial starts from; the parameters below replace its values
  arch: transformer
params:
  lr: {loguniform: [1.0e-4, 3.0e-3]}
  seq_len: {choice: [8, 12, 16, 24]}
  frame_interval_s: {choice: [2.0, 5.0, 10.0]}
  latent_dim: {choice: [128, 256, 512]}
  d_model: {choice: [64, 128, 256]}
  n_head: {choice: [4, 8]}
  n_layer: {randint: [2, 8]}
  dropout: {uniform: [0.0, 0.2]}
  window_mode: {choice: [sliding, slots]}
# Configurations tried first (the medium preset as is), then TPE takes over.
initial:
  - {lr: 1.0e-3, seq_len: 12, frame_interval_s: 5.0, latent_dim: 256, d_model: 128, n_head: 8, n_layer: 4,
     dropout: 0.05, window_mode: sliding}
