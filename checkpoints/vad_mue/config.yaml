name: vad_mue
out_dir: runs/train
seed: 0
device: auto
amp: true
threads: 1
ddp_find_unused: true
model:
  name: vad_small
  overrides:
    mue: true
    encoder_stages: 2
    agent_query_init: dense
    map_dense_aux: true
    map_head_mode: sampling
    map_query_init: reader
    plan_prior: ego_mlp
  anchors: fit
  allow_custom: false
data:
  train:
  - real-train
  - real-train
  - real-train
  - real-train
  - views:real-train
  - procedural:150:1
  val: ''
  batch_size: 16
  num_workers: 0
  sample: {}
  perception: {}
  augment:
    mirror_prob: 0.5
  cache_dir: cache/samples
optim:
  lr: 0.002
  weight_decay: 0.01
  betas:
  - 0.9
  - 0.999
  warmup_steps: 50
  min_lr_ratio: 0.05
  grad_clip: 10.0
schedule:
  epochs: 0
  max_steps: 1000
checkpoint:
  every_steps: 100
  keep_last: 1
  keep_best: 0
  metric: val/total
  mode: min
log:
  every_steps: 10
  tensorboard: true
  progress: false
