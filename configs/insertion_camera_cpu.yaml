# Insertion from the top camera at 120x160 (+ the 14 joint positions; no object poses), the insertion CPU preset
# with a ResNet-18 image encoder trained from scratch, batch 8. Insertion does not learn from state yet (README).
output_dir: outputs/insertion_camera_cpu
scene:
  task: insertion
  obs_type: pixels_agent_pos
  cameras: [top]
  # A quarter of ACT's 480x640 each way (the same view, 16x fewer pixels). Training reads
  # 120x160 video as fast as 96x128 and 2.9x faster than 240x320 (benchmarks/camera_data_path.py).
  observation_height: 120
  observation_width: 160
  episode_length: 400
collection:
  expert:
    grasp_hysteresis: true
  post_success_steps: 5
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
  n_vae_encoder_layers: 2
  chunk_size: 20
  n_action_steps: 10
  optimizer_lr: 0.001
  # ACT's default mapping has no ENV entry: object poses (m) would reach the network unnormalized.
  normalization_mapping:
    VISUAL: MEAN_STD
    STATE: MEAN_STD
    ENV: MEAN_STD
    ACTION: MEAN_STD
  # ResNet-18 from scratch: nothing is downloaded here (the GPU presets use ImageNet weights).
  vision_backbone: resnet18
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
  # ~1.3 steps/s at batch 8 on the 2 cores (the image encoder dominates): 3000 steps take ~40 min.
  steps: 3000
  batch_size: 8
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
