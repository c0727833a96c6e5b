# The tracker's settings on the orthophoto world (2026-12-22): the medium preset as it is, served with
# the thumbnail map; one seed and 5 epochs per configuration, since with the thumbnail map the served
# fix hardly depends on the model (docs/results/tune-autzen-auc-2026-12-22/).
base:
  preset: medium
  arch: transformer
params:
  map.descriptor: thumbnail
  tracker.particles: {choice: [250, 500, 1000]}
  tracker.likelihood_gain: {loguniform: [10.0, 60.0]}
  tracker.heading_noise_deg: {uniform: [2.0, 10.0]}
  tracker.position_noise_m: {uniform: [0.2, 1.5]}
  tracker.injected: {choice: [10, 20, 40]}
  tracker.proposals_lost: {choice: [4, 8, 16]}
  tracker.lost_score: {uniform: [0.05, 0.2]}
initial:
  - {map.descriptor: thumbnail, tracker.particles: 500, tracker.likelihood_gain: 25.0, tracker.heading_noise_deg: 5.0,
     tracker.position_noise_m: 0.5, tracker.injected: 20, tracker.proposals_lost: 8, tracker.lost_score: 0.1}
