# Transfer cube, state observations, a small ACT on CPU (2 cores): 4 rounds of HG-DAgger after 20 demos.
# BC tuning (issue 5; `benchmarks/bc_baseline.py`, 50 demos, 40 held-out seeds, 1 torch thread, machine shared):
#   ACT's default normalization_mapping has no "ENV" entry, so `observation.environment_state` (object poses in
#   metres, std ~5 cm) reaches the network unnormalized next to unit-variance joints; mapping ENV to MEAN_STD
#   took a VAE-less ACT from 5/40 (8000 steps) to 10/40 (5000 steps). With the CVAE (as here): 15/40 = 37.5%
#   (Wilson [24%, 53%]) after 3000 steps at lr 1e-3 / batch 32 / chunk 20 / 10 action steps, with or without it;
#   7/40 with training seed 1 (the seed-to-seed spread is that large).
#   Worse, measured on the same demos: chunk 50 / 25 steps 3/40; re-planning every step (n_action_steps 1) 1/40,
#   with temporal ensembling 0.01 1/40 and -0.05 2/40; 5 action steps 7/40; 20 steps 2/40 (no CVAE); no CVAE
#   for 12000 steps 0/40 (lower loss, worse closed loop).
#   The policy's typical failure: it stops a few hundredths of a radian short of where the expert closes a
#   gripper (the joints' friction dead band holds it there) and never closes; open-loop chunks carry it through.
#   60% was not reached.
#   A cosine LR decay (below) vs the constant LR: 12/40 and 17/40 vs 15/40 and 7/40 (training seeds 0 and 1).
#   Later (README table): the preset 17/40; 9000 steps 4/40; relative action chunks (train.relative_actions)
#   10/40 (grasps 39/40, stalls carrying); DART demos (demos.execution_noise_std 0.02 white / 0.01 corr 0.9) 0/40
#   and 6/40; relative chunks on break_friction demos 7/40.
# The preset is the configuration in which the loop was measured to beat BC per expert label (README,
# `benchmarks/dagger_vs_bc.py --reeval 200`): relative action chunks and the expert's break_friction labels;
# HG-DAgger after round 4 56% [50, 63] on 200 held-out seeds with 4884 labels, BC at most 31% [25, 38] (3319
# labels; 7% at 10270); with seed 1, 35% [29, 42] (5349 labels) against BC's best 26% [20, 32] (10357 labels).
# Its own BC on 50 demos is weaker than the absolute preset's (7/40 against 17/40).
# Rounds 1..4 warm-start from the previous round and fine-tune 1500 steps on the aggregate.
output_dir: outputs/transfer_cube_cpu
task: transfer_cube
obs_type: state
episode_length: 400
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
  # ACT on action chunks relative to the state each starts from (grippers absolute).
  relative_actions: true
  log_freq: 200
  view:
    mode: weighted
    onset_weight: 4.0
    onset_window: 10
