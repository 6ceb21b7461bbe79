# VAD-style baseline (Table 3 ID-1): deterministic map, one plan per command, no selection.
# The paper's camera setting on full nuScenes: ResNet-50 on the six cameras at 256 x 704, lift-splat
# BEV (0.5 m cells, 59 depth bins of 1 m), D = 256, 6 layers, 8 heads, 100 map queries x 20 points,
# 6 motion modes, 6 plan modes per command (1 for the VAD baseline), T_f = 6 (registry name vad_base_cam_paper).
#
# Data: `uncad convert nuscenes --dataroot /data/nuscenes --version v1.0-trainval --workers 8
#        --out data/nuscenes_uncad` writes the samples and camera records (README "nuScenes with cameras").
# Check the setting on a GPU first: `python scripts/gpu_check.py configs/nuscenes/vad_base.yaml`.
# data.train / data.val are camera sources `nuscenes-converted:DIR[:SPLIT[:DATAROOT]]` (uncad.data.sources):
#   DIR = the converter's --out folder (PLACEHOLDER: data/nuscenes_uncad), SPLIT = train | val (the
#   devkit's official lists), DATAROOT = the nuScenes dataroot (optional: default the one recorded
#   in DIR/manifest.json). Train: `uncad train THIS.yaml` (or torchrun --nproc_per_node 8 -m uncad.cli train THIS.yaml).
#
# ESTIMATES, NOT MEASURED (no GPU has run this config yet; scripts/gpu_check.py measures them):
#   GPU memory for training: ~3 GB per GPU at batch 1 with AMP (ResNet-50 up to layer3 on 6 x 256 x 704 images ~1-1.5 GB, lifted features ~0.2 GB, heads ~1 GB)
#   time per epoch (28,130 train samples): ~1.2 h on one A100-class GPU (~0.15 s per training step at batch 1, Hungarian matching on the CPU included); ~10 min on 8 GPUs
#   published inference speed of the paper's model: VAD-Base 4.5 FPS, VAD-Tiny 16.8 FPS (RTX 3090, VAD paper)
name: nuscenes_vad_base
out_dir: runs/nuscenes
seed: 0
device: auto
amp: true
model:
  name: vad_base_cam_paper
  overrides: {}
  anchors: fit
data:
  train: ["nuscenes-converted:data/nuscenes_uncad:train"]
  val: "nuscenes-converted:data/nuscenes_uncad:val"
  batch_size: 1
  num_workers: 8
optim:
  lr: 0.0002
  weight_decay: 0.01
  warmup_steps: 500
  min_lr_ratio: 0.001
  grad_clip: 35.0
schedule:
  epochs: 60
  max_steps: 0
checkpoint:
  every_steps: 0
  keep_last: 2
  keep_best: 1
log:
  every_steps: 50
  tensorboard: true
  progress: true
selection:
  # The plan selection that validation runs and the checkpoints start from (uncad.selection,
  # docs/ucas.md): own = as the model's switches say (the top-scored plan (one plan per command)), with the family's UCAS
  # thresholds; add any UCASConfig key (e.g. nll_threshold: 3.0) to change one.
  rule: own
