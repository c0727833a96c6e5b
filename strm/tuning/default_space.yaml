# strm tune's default search space: the parameters the paper searched, and the options added since.
# Each parameter is one of
#   {loguniform: [low, high]}  {uniform: [low, high]}  {quniform: [low, high, step]}
#   {randint: [low, high]} (both ends included)  {choice: [a, b, ...]}  or a fixed value.
# Names are `strm train` fields (lr, window_mode, augment, ...), model fields (STRMConfig: seq_len,
# frame_interval_s, latent_dim, d_model, n_head, n_layer, dropout, ...), or the served fix's settings:
# map.NAME (the latent map: descriptor, k, temperature, gate_factor, min_gate_m, refine) and tracker.NAME
# (strm.bundle.manifest.TrackerSettings: particles, likelihood_gain, sample_step_px, ...). Those go into
# best.json's "serving", travel with the trained checkpoint, and `strm export` keeps them.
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
  map.descriptor: {choice: [mu, thumbnail]}
  tracker.particles: {choice: [250, 500, 1000]}
  tracker.likelihood_gain: {loguniform: [10.0, 60.0]}
  tracker.sample_step_px: {choice: [2, 3]}
# Configurations tried first (the medium preset as is), then TPE takes over.
initial:
  - {lr: 1.0e-3, seq_len: 12, frame_interval_s: 5.0, latent_dim: 256, d_model: 128, n_head: 8, n_layer: 4,
     dropout: 0.05, window_mode: sliding, map.descriptor: mu, tracker.particles: 500, tracker.likelihood_gain: 25.0,
     tracker.sample_step_px: 2}
