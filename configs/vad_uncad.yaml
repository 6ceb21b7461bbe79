# VAD-style + UncAD (Table 3 ID-5): MUE Laplace map, UGPnP, UCAS selection.
# Small CPU size (D=64, 2 layers). Trained by `uncad demo --train` (or `uncad train configs/vad_uncad.yaml`);
# the shipped checkpoints/vad_uncad was trained with exactly this file, seed 0.
name: vad_uncad
out_dir: runs/train
seed: 0
threads: 2
model:
  name: vad_uncad
  overrides: {}
  anchors: fit
data:
  # Procedural scenes give volume (~4,200 samples); the 263 real-train samples are listed four
  # times so real driving is ~20% of what the planner sees. real-val is never trained on.
  train: [real-train, real-train, real-train, real-train, "procedural:150:1"]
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
  max_steps: 500  # x 16 = 8,000 samples (~1.5 passes), a few minutes per model on 2 free cores
checkpoint:
  every_steps: 250
  keep_last: 1
  keep_best: 0
log:
  every_steps: 10
  tensorboard: true
  progress: true
