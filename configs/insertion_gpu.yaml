# Insertion from the top camera (480x640) with LeRobot's default ACT (ResNet-18 backbone, ImageNet weights:
# downloaded by torchvision on first use, or pre-seed $TORCH_HOME), for one GPU.
output_dir: outputs/insertion_gpu
scene:
  task: insertion
  obs_type: pixels_agent_pos
  cameras: [top]
  observation_height: 480
  observation_width: 640
  episode_length: 400
initial_demos: 50
rounds: 4
episodes_per_round: 20
eval:
  episodes: 50
  num_envs: 8
collection:
  num_envs: 8
  use_videos: true
seed: 0
policy:
  type: act
  push_to_hub: false
  device: cuda
strategy:
  type: hg_dagger
train:
  steps: 20000
  batch_size: 8
  num_workers: 4
  mode: finetune
  view:
    mode: labels
