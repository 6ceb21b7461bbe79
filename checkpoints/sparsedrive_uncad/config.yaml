name: sparsedrive_uncad
out_dir: runs/r19/ship
seed: 0
device: auto
amp: true
threads: 1
ddp_find_unused: true
model:
  name: sparsedrive_uncad
  overrides:
    in_channels: 12
    encoder_stages: 2
    agent_query_init: dense
    agent_velocity: true
    agent_velocity_from_raster: true
    agent_reader_proposals_eval: true
    agent_reader_split: true
    agent_reader_keep: true
    agent_reader_dedup: true
    agent_reader_restore: true
    agent_free_space_gate: true
    agent_score_fusion: geomean
    map_snap_radius: 2.0
    map_dense_aux: true
    map_head_mode: sampling
    map_query_init: reader
    map_loss:
      nll_beta: 1.0
    plan_prior: ego_mlp
    plan_score_prior: true
    loss:
      plan_cls_loss: ce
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
  - recover:real-train
  - recover:real-train
  - recover:views:real-train
  val: ''
  batch_size: 16
  num_workers: 0
  sample:
    future_steps: 6
    history_steps: 2
    step_seconds: 0.5
    source_hz: 10.0
    start_offset: 0
    roi_x:
    - -30.0
    - 30.0
    roi_y:
    - -15.0
    - 15.0
    map_points: 20
    drivable_half_extent: 51.2
    obstacle_half_extent: 51.2
    min_element_length: 1.0
    min_crossing_area: 1.0
    min_future_steps: 1
  perception:
    resolution: 0.5
    roi_x:
    - -30.0
    - 30.0
    roi_y:
    - -15.0
    - 15.0
    preset: clear
    occlusion: true
    occlusion_range_m: 50.0
    line_width_px: 1
    dropout_block_px: 4
    shift_std_m: 0.15
    rot_std_rad: 0.004
    range_decay_m: 150.0
    dropout: 0.02
    blur_sigma_px: 0.0
    clutter_rate: 1.0
    noise_std: 0.02
    agent_miss_prob: 0.0
    memory_seconds:
    - 1.0
    - 2.0
    memory_channels: true
  augment:
    rotate_max_rad: 0.0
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
  ema_decay: 0.0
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
selection:
  rule: own
  use_uncertainty: null
  use_boundary: null
  use_agents: null
  boundary_score_min: null
  boundary_score_is_logit: null
  boundary_top_class_only: null
  nll_threshold: null
  boundary_distance: null
  agent_score_min: null
  agent_score_inclusive: null
  ignore_agents_behind: null
  added_contact_only: null
  boundary_footprint: null
  static_displacement: null
  ego_length: null
  ego_width: null
  ego_scale: null
  ego_forward_offset: null
  clear_all_flagged: null
  penalty: null
  lane_keep: null
  lane_keep_ramp: null
  lane_keep_max_b: null
