base: ../data.yaml
# Paper-size AutoBot (Girgis et al., ICLR 2022): d = 128, 2 + 2 blocks, 16 heads, K = 6.
model:
  name: autobot_joint
  hidden_dim: 128
  num_heads: 16
  num_encoder_blocks: 2
  num_decoder_blocks: 2
  feedforward_dim: 384
  dropout: 0.1
  num_modes: 6
optim:
  lr: 7.5e-4
  adam_eps: 1.0e-4
  grad_clip: 5.0
  milestones: [5, 10, 15, 20]
  gamma: 0.5
trainer:
  max_epochs: 25
  precision: 32-true  # bf16-mixed: see benchmarks/autobot_speed.py; it helps on GPUs
