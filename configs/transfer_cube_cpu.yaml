# Transfer cube, state observations, a small ACT on CPU (2 cores): 4 rounds of HG-DAgger after 20 demos.
# BC tuning (issue 5, 50 demos, 40 held-out seeds, 2 shared cores, 1 torch thread): lr 1e-3 / batch 32 / chunk 20 / 10
# action steps gave 15/40 (37.5%, Wilson [24%, 53%]) after 3000 steps from scratch; 2000 steps here keep 5 trainings
# within the hour, but measured from scratch they gave only 6/40 (15%, [7%, 29%]); warm starts add 2000 per round.
# Temporal ensembling (0.01) was worse (3/40 on a 1500-step model); 60% was not reached.
output_dir: outputs/transfer_cube_cpu
task: transfer_cube
obs_type: state
episode_length: 400
initial_demos: 20
rounds: 4
episodes_per_round: 10
eval_episodes: 40
seed: 0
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
  steps: 2000
  batch_size: 32
  warm_start: true
  log_freq: 200
  view:
    mode: weighted
    onset_weight: 4.0
    onset_window: 10
