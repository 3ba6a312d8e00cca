# Transfer cube, state observations, a small diffusion policy on CPU (2 cores): 20 demos, then 4 rounds of
# HG-DAgger. The ACT preset (transfer_cube_cpu.yaml) with its policy swapped: a 1-D UNet of (64, 128, 256) over
# 2 observation steps, 16-step horizon, 8 executed; DDIM with 10 denoising steps at inference (DDPM's 100 would
# cost 10x per chunk); the network predicts the clean action chunk (prediction_type: sample), not the noise: at
# this training length the noise-predicting default samples chunks 0.1 rad apart where every demo acts alike
# (README, "Diffusion"); the loss masked past a labelled segment; object poses min-max normalized like the state.
# HG-DAgger's gate at half the ACT preset's distances (0.15 / 0.05): this policy's right arm drifts 0.1-0.25 rad
# off the label in REACH before it closes the gripper early, and at 0.3 the gate fired only at the close.
output_dir: outputs/transfer_cube_diffusion_cpu
scene:
  task: transfer_cube
  obs_type: state
  episode_length: 400
collection:
  expert:
    # Labels that push friction-stalled shoulder / elbow joints a full dead band (DAgger labels at stalled states).
    break_friction: true
  post_success_steps: 50
initial_demos: 20
rounds: 4
episodes_per_round: 10
eval:
  episodes: 40
seed: 0
policy:
  type: diffusion
  n_obs_steps: 2
  horizon: 16
  n_action_steps: 8
  drop_n_last_frames: 7
  down_dims: [64, 128, 256]
  kernel_size: 5
  n_groups: 8
  diffusion_step_embed_dim: 64
  noise_scheduler_type: DDIM
  num_train_timesteps: 100
  num_inference_steps: 10
  prediction_type: sample
  do_mask_loss_for_padding: true
  optimizer_lr: 0.001
  normalization_mapping:
    VISUAL: MEAN_STD
    STATE: MIN_MAX
    ENV: MIN_MAX
    ACTION: MIN_MAX
  pretrained_backbone_weights: null
  push_to_hub: false
  device: cpu
strategy:
  type: hg_dagger
  threshold: 0.15
  window: 3
  release_threshold: 0.05
  release_window: 5
  min_takeover_steps: 10
train:
  steps: 3000
  batch_size: 32
  mode: finetune
  # Cosine decay from the policy's optimizer_lr (peak_lr = optimizer_lr) to decay_lr; warm-started rounds with
  # fewer steps get the schedule scaled to their own length.
  scheduler:
    type: cosine_decay_with_warmup
    num_warmup_steps: 100
    num_decay_steps: 3000
    peak_lr: 0.001
    decay_lr: 1.0e-05
  round_steps: 1500
  log_freq: 200
  # Every expert label once, uniformly (HG-DAgger's aggregate): the weighted view's onset oversampling grows with
  # the aggregate and pulled later rounds below earlier ones (README, "HG-DAgger's fallback").
  view:
    mode: labels
