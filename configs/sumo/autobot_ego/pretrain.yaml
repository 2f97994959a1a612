base: model.yaml
stage: pretrain
run_dir: runs/sumo/autobot_ego/pretrain
mask:
  task: pretrain
  profile: pointwise
  ratio: 0.75
  target_policy: all
trainer:
  # every row decoded as its own ego: the casts around its large attention inputs outweigh AMX here
  # (CPU preset, batch 32: 3.6 s per step in fp32 against 4.4 s in bf16-mixed, same run)
  precision: 32-true
