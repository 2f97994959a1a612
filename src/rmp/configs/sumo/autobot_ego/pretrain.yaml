base: model.yaml
stage: pretrain
run_dir: runs/sumo/autobot_ego/pretrain
mask:
  task: pretrain
  profile: pointwise
  ratio: 0.75
  target_policy: all
pretrain:
  # every row is reconstructed as its own ego, so decoding all of them costs N task decoders: a
  # training step decodes 2 random rows per scene that have hidden cells (every agent is still
  # reconstructed, over the steps; validation decodes every real row). CPU preset, batch 32, same run:
  # 1.00 s per step for every row (fp32; bf16-mixed was slower there), 0.39 s for 2 rows in fp32,
  # 0.30 s in bf16-mixed (the model.yaml default). null: every row in every step.
  decode_rows: 2
