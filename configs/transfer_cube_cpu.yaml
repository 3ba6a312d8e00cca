# Transfer cube, state observations, a small ACT on CPU (2 cores): 4 rounds of HG-DAgger after 20 demos.
# BC on 50 demos with this preset (`benchmarks/bc_baseline.py`, 40 held-out seeds, 1 torch thread): 35/40 and 37/40
# (seeds 0 / 1; 81.5% and 95% on 200 held-out seeds). HG-DAgger reaches BC's best with 0.4-0.7x its expert labels
# (`benchmarks/dagger_vs_bc.py`, three seeds, README). What made the difference: demos recorded
# `post_success_steps` (50) past the first success; before, every demo ended at the first touch of the handover,
# the left gripper's closing was labelled on a frame or two, and the policy held the cube between open fingers
# (BC 17/40 at best over a dozen variants, see the README).
# ACT's default normalization_mapping has no "ENV" entry, so `observation.environment_state` (object poses in
# metres, std ~5 cm) would reach the network unnormalized next to unit-variance joints: mapped to MEAN_STD below.
# The LR decays on a cosine (LeRobot's scheduler config); relative action chunks (train.relative_actions) are
# worse here (2/40 on 50 demos with post-success steps).
# Rounds 1..4 warm-start from the previous round and fine-tune 1500 steps on the aggregate.
output_dir: outputs/transfer_cube_cpu
task: transfer_cube
obs_type: state
episode_length: 400
post_success_steps: 50
initial_demos: 20
rounds: 4
episodes_per_round: 10
eval_episodes: 40
seed: 0
expert:
  # Labels that push friction-stalled shoulder / elbow joints a full dead band (DAgger labels at stalled states).
  break_friction: true
policy:
  type: act
  dim_model: 128
  dim_feedforward: 512
  n_heads: 4
  n_encoder_layers: 2
  n_decoder_layers: 1
  n_vae_encoder_layers: 2
  chunk_size: 20
  n_action_steps: 10
  optimizer_lr: 0.001
  normalization_mapping:
    VISUAL: MEAN_STD
    STATE: MEAN_STD
    ENV: MEAN_STD
    ACTION: MEAN_STD
  pretrained_backbone_weights: null
  push_to_hub: false
  device: cpu
strategy:
  type: hg_dagger
  threshold: 0.3
  window: 3
  release_threshold: 0.1
  release_window: 5
  min_takeover_steps: 10
train:
  steps: 3000
  batch_size: 32
  warm_start: true
  # Cosine decay from the policy's optimizer_lr (peak_lr = optimizer_lr) to decay_lr; warm-started rounds with
  # fewer steps get the schedule scaled to their own length.
  scheduler:
    type: cosine_decay_with_warmup
    num_warmup_steps: 100
    num_decay_steps: 3000
    peak_lr: 0.001
    decay_lr: 1.0e-05
  warm_start_steps: 1500
  log_freq: 200
  view:
    mode: weighted
    onset_weight: 4.0
    onset_window: 10
