# Campus, scored as served without the tracker (2026-12-22): the default space less its tracker.*
# entries (export drops the tracker on campus: it does not help the validation drive), plus the two
# map settings that weigh the refined fix most. The first point is the medium preset as it is.
base:
  preset: medium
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
  map.k: {choice: [2, 4, 8]}
  map.temperature: {loguniform: [0.005, 0.1]}
initial:
  - {lr: 1.0e-3, seq_len: 12, frame_interval_s: 5.0, latent_dim: 256, d_model: 128, n_head: 8, n_layer: 4,
     dropout: 0.05, window_mode: sliding, map.descriptor: mu, map.k: 4, map.temperature: 0.02}
