# The README's main job: a small simulated DAgger run on the embedded default (transfer cube, state observations,
# a small ACT on CPU): 10 expert demos, then 2 rounds of beta-DAgger with 5 rollouts each, evaluated on 10
# held-out seeds per round. Sized for <= 10 minutes on 2 cores.
output_dir: outputs/demo
scene:
  task: transfer_cube
  obs_type: state
  episode_length: 400
initial_demos: 10
rounds: 2
episodes_per_round: 5
eval:
  episodes: 10
seed: 0
policy:
  type: act
  dim_model: 128
  dim_feedforward: 512
  n_heads: 4
  n_encoder_layers: 2
  n_decoder_layers: 1
  # No CVAE: its posterior collapses on the scripted expert's unimodal demos (README, "ACT without its CVAE").
  use_vae: false
  chunk_size: 20
  n_action_steps: 10
  optimizer_lr: 0.001
  # ACT's default mapping has no ENV entry: object poses (m) would reach the network unnormalized.
  normalization_mapping:
    VISUAL: MEAN_STD
    STATE: MEAN_STD
    ENV: MEAN_STD
    ACTION: MEAN_STD
  pretrained_backbone_weights: null
  push_to_hub: false
  device: cpu
strategy:
  type: dagger
  beta: 0.5
  schedule: linear
  slope: 0.25
  # One coin flip per executed chunk (n_action_steps): per-step mixing leaves a chunk ~2 valid targets of 20 and
  # pulled β-DAgger below its round-0 policy (README, "β-DAgger's decline").
  block: 10
train:
  steps: 600
  batch_size: 32
  mode: finetune
  # Cosine decay from the policy's optimizer_lr (peak_lr = optimizer_lr) to decay_lr; warm-started rounds with
  # fewer steps get the schedule scaled to their own length.
  scheduler:
    type: cosine_decay_with_warmup
    num_warmup_steps: 20
    num_decay_steps: 600
    peak_lr: 0.001
    decay_lr: 1.0e-05
  log_freq: 200
  view:
    mode: all
