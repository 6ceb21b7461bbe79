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
  mirror_prob: 0.5
  num_samples: 15556
  config: /work/main/configs/vad_base.yaml
  mirror_copies: true
seed: 0
steps: 3000
batch_size: 256
lr: 0.001
hidden: 128
history_steps: 2
future_steps: 6
scale: 10.0
