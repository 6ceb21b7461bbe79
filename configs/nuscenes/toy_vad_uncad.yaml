# Toy twin of vad_uncad.yaml: the same camera data path at CPU size (registry name
# vad_uncad_cam_toy: ResNet-18 stem + 2 stages on 32 x 64 images, 1 m BEV cells). It checks that
# a conversion trains end to end in minutes, not the paper's figures.
#
# Data: a camera source of uncad.data.sources, `nuscenes-converted:DIR[:SPLIT[:DATAROOT]]`:
#   DIR      the folder of `uncad convert nuscenes --out DIR` (PLACEHOLDER: data/nuscenes_uncad)
#   SPLIT    train | val | test | unlisted | all (the devkit's official scene lists; v1.0-mini
#            has train and val)
#   DATAROOT optional; default: the nuScenes dataroot the conversion recorded in DIR/manifest.json
# e.g. `uncad train configs/nuscenes/toy_vad_uncad.yaml data.train=[nuscenes-converted:/tmp/nu:train]
#       data.val=nuscenes-converted:/tmp/nu:val`. The SparseDrive-style twin: model.name=sparsedrive_uncad_cam_toy.
name: nuscenes_toy_vad_uncad
out_dir: runs/nuscenes
seed: 0
device: auto
amp: true
threads: 1
model:
  name: vad_uncad_cam_toy
  overrides: {}
  anchors: fit
data:
  train: ["nuscenes-converted:data/nuscenes_uncad:train"]
  val: "nuscenes-converted:data/nuscenes_uncad:val"
  batch_size: 4
  num_workers: 0
optim:
  lr: 0.001
  weight_decay: 0.01
  warmup_steps: 10
  min_lr_ratio: 0.05
  grad_clip: 10.0
schedule:
  epochs: 5
  max_steps: 0
checkpoint:
  every_steps: 0
  keep_last: 2
  keep_best: 1
log:
  every_steps: 10
  tensorboard: false
  progress: true
selection:
  # The plan selection that validation runs and the checkpoints start from (uncad.selection,
  # docs/ucas.md): own = as the model's switches say (UCAS), with the family's UCAS
  # thresholds; add any UCASConfig key (e.g. nll_threshold: 3.0) to change one.
  rule: own
