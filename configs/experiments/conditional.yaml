# Study 2 (issue 16): conditional prediction. AutoBot-Joint given the ego's planned future, scratch vs
# RMP, against the same model trained without the ego's future (the gain from conditioning itself).
#   rmp experiment conditional [--report | --quick]
study: conditional
title: "Conditional prediction on SUMO (AutoBot-Joint): given the ego's future, scratch vs RMP"
description: >
  `conditional` runs see the ego's planned future (the SUMO ego is not the focal agent); `motion` runs
  of the same network do not. Every run is scored on the same agents: every agent with a future
  except the ego, in the samples whose ego is not the focal agent (the motion models are run under
  their own mask and scored on that set), so the difference between the two tasks is the gain from
  conditioning. One pretraining per seed serves both tasks.
data: data/sumo
seeds: [0, 1, 2]
budget:                          # steps of 32 scenarios; scratch: 600
  unit: steps
  pretrain: 300
  finetune: 300
  validate_every: 100
models:
  autobot_joint: {configs: [presets/cpu.yaml]}
overrides: [data.batch_size=32, trainer.limit_val_batches=10, trainer.log_every_n_steps=10]
defaults:
  model: autobot_joint
  init_decoder: true
runs:
  - task: [conditional, motion]
    init: [scratch, rmp]
evaluate:
  split: test
  scored: conditional
report:
  metrics: [argoverse/min_ade, nuscenes/min_ade, argoverse/min_fde, argoverse/mr, argoverse/brier_min_fde, argoverse/joint_min_ade]
  figure: bars
  figure_metric: nuscenes/min_ade
  references:
    - {label: "vs scratch (equal total budget)", set: {init: scratch}}
    - {label: "vs the same model without the ego's future", set: {task: motion}}
estimate: >
  12 runs, 3 pretrainings: about 3 h 45 min.
  Planning figures (batch 32, CPU preset, 2 cores shared with other jobs): a task step takes about
  1.0 s (AutoBot-Ego), 1.85 s (AutoBot-Joint), 2.2 s (HiVT-64); a pretraining step 1.7 s, 1.9 s, 2.2 s;
  plus validation and two evaluation passes of the 3,000 test scenarios per run. On an idle machine
  expect about half.
quick:
  seeds: [0, 1]
  budget: {pretrain: 2, finetune: 2, validate_every: 2}
  overrides: [data.workers=0, data.max_agents=6, data.max_polylines=16, data.batch_size=16, data.eval_batch_size=32,
              trainer.limit_val_batches=1, trainer.log_every_n_steps=1, optim.warmup_steps=2]
  models:
    autobot_joint: {overrides: [model.hidden_dim=32, model.num_heads=4, model.feedforward_dim=64]}
