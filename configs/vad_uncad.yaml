# VAD-style + UncAD (Table 3 ID-5): MUE Laplace map, UGPnP, UCAS selection.
# Small CPU size (D=64, 2 layers). Trained by `uncad demo --train` (or `uncad train configs/vad_uncad.yaml`);
# the shipped checkpoints/vad_uncad was trained with exactly this file, seed 0.
name: vad_uncad
out_dir: runs/train
seed: 0
threads: 1
model:
  name: vad_uncad
  overrides:
    # the raster with temporal memory in channels of its own (data.perception below): 8 + 4 channels
    in_channels: 12
    # The CPU training recipe (docs/training_recipe.md): 2 encoder stages (30 x 15 BEV cells of
    # 2 m), CenterNet-style dense agent proposals, a dense map segmentation
    # auxiliary loss, map features sampled at the element points; the first 25 map queries start
    # on what the no-learning raster reader traces in the input; plan modes are offsets from a
    # frozen ego-status MLP fitted on the training set, and their scores start at each
    # mode's winner log-frequency.
    encoder_stages: 2
    agent_query_init: dense
    # agents' velocity estimated beside their boxes; motion modes are offsets from its constant-velocity
    # extrapolation (docs/training_recipe.md, "Agent velocity")
    agent_velocity: true
    # eval only (training is identical with or without it): each detection's velocity re-read from the
    # raster's occupancy now and 1 s ago around the head's estimate (docs/training_recipe.md, "Velocity from the raster")
    agent_velocity_from_raster: true
    # eval only, chosen on real-train (docs/training_recipe.md, "Detection at eval time"): the agent queries
    # start on the no-learning reader's blobs of the input occupancy, detections on visible free space are
    # suppressed, and each detection's score is the geometric mean of the decoder's and its proposal's
    agent_reader_proposals_eval: true
    agent_reader_split: true
    agent_reader_keep: true
    agent_reader_dedup: true
    # eval only, chosen on real-train (docs/training_recipe.md, "Restored blobs"): a query that left its blob
    # while no other detection stands there goes back onto it
    agent_reader_restore: true
    agent_free_space_gate: true
    agent_score_fusion: geomean
    # eval only, chosen on real-train (docs/training_recipe.md, "Map points snapped to the raster"): each
    # reported divider / boundary point moves to the centroid of its class's lit raster pixels within 2 m
    map_snap_radius: 2.0
    map_dense_aux: true
    map_head_mode: sampling
    map_query_init: reader
    # MUE's Laplace NLL with every coordinate weighted by its own b (no gradient through the weight;
    # docs/training_recipe.md, "The same pull on every point"): the hidden, uncertain points get
    # the pull the confident ones get, and b keeps its optimum (round 19, chosen on training data)
    map_loss: {nll_beta: 1.0}
    plan_prior: ego_mlp
    plan_score_prior: true
    # mode scores by softmax cross-entropy on the winner: the ranking the top plan and UCAS read
    loss: {plan_cls_loss: ce}
  anchors: fit
data:
  # Temporal memory (docs/data.md): the sensor's own views of 1 s and 2 s ago, warped into the current
  # frame, in four channels of their own beside the current view (docs/training_recipe.md, round 6)
  perception: {memory_seconds: [1.0, 2.0], memory_channels: true}
  # Real driving first: the 263 real-train samples listed four times, every tracked vehicle of
  # the training logs as an ego (views:real-train, ~9,000 samples from the same logs), and
  # procedural scenes for volume (~4,200). real-val is never trained on.
  # Recovery views (round 6, docs/data.md): the ego displaced 0.5-1.5 m off its logged path, its
  # future driving back, on the training logs and their vehicle views (~3,000 samples)
  train: [real-train, real-train, real-train, real-train, "views:real-train", "procedural:150:1",
          "recover:real-train", "recover:real-train", "recover:views:real-train"]
  val: ""
  batch_size: 16
  augment: {mirror_prob: 0.5}
  cache_dir: cache/samples
optim:
  lr: 0.002
  weight_decay: 0.01
  warmup_steps: 50
  min_lr_ratio: 0.05
  grad_clip: 10.0
schedule:
  epochs: 0
  max_steps: 1000  # x 16 = 16,000 samples (~1.3 passes); ~17 CPU-minutes per model on one thread
checkpoint:
  every_steps: 100
  keep_last: 1
  keep_best: 0
log:
  every_steps: 10
  tensorboard: true
  progress: false
selection:
  # The plan selection that validation runs and the checkpoints start from (uncad.selection,
  # docs/ucas.md): own = as the model's switches say (UCAS), with the family's UCAS
  # thresholds; add any UCASConfig key (e.g. nll_threshold: 3.0) to change one.
  rule: own
