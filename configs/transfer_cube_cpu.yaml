# Transfer cube, state observations, a small ACT on CPU (2 cores): 20 demos, then 4 rounds of HG-DAgger.
# The measured BC and DAgger-vs-BC setting (README, Benchmarks). ENV features are normalized (ACT's default
# mapping has none); the LR decays on a cosine; rounds 1..4 warm-start and fine-tune 1500 steps.
output_dir: outputs/transfer_cube_cpu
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
