# SparseDrive-style baseline: sparse sampling heads, 6 plans per command, agent-only CAS.
# Small CPU size (D=64, 2 layers). Trained by `uncad demo --train` (or `uncad train configs/sparsedrive_base.yaml`);
# the shipped checkpoints/sparsedrive_base was trained with exactly this file, seed 0.
name: sparsedrive_base
out_dir: runs/train
seed: 0
threads: 2
model:
  name: sparsedrive_base
  overrides: {}
  anchors: fit
data:
  # real-train logs plus procedural scenes for volume; real-val is never trained on.
  train: [real-train]
  val: ""
  batch_size: 16
  augment: {mirror_prob: 0.5}
  cache_dir: cache/samples
optim:
  lr: 0.001
  weight_decay: 0.01
  warmup_steps: 50
  min_lr_ratio: 0.05
  grad_clip: 10.0
schedule:
  epochs: 0
  max_steps: 600
checkpoint:
  every_steps: 200
  keep_last: 1
  keep_best: 0
log:
  every_steps: 10
  tensorboard: true
  progress: true
