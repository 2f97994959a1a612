# Study 1 (issue 16): motion prediction, scratch vs RMP pretraining + fine-tuning, three backbones.
#   rmp experiment motion            # the missing runs -> results/motion/*.json
#   rmp experiment motion --report   # -> docs/results/motion.md, motion.png
#   rmp experiment motion --quick    # tiny, into a temporary folder
study: motion
title: "Motion prediction on SUMO: scratch vs RMP (75 % pointwise) + fine-tuning"
description: >
  Every future cell hidden; the focal agent (AutoBot-Ego) or every scored agent (AutoBot-Joint,
  HiVT-64) is predicted. RMP pretrains on 75 % pointwise masks over history and future, then
  fine-tunes from the whole pretrained model; scratch trains the same network on the task for the
  same total number of training scenarios.
data: data/sumo                # rmp data sumo data/sumo  (20,000 / 3,000 / 3,000 windows)
seeds: [0, 1, 2]
# Steps of data.batch_size (32) scenarios. Scratch: pretrain + finetune = 500 steps.
budget:
  unit: steps
  pretrain: 250
  finetune: 250
  validate_every: 125
# CPU scale on 2 cores: the CPU preset for AutoBots; HiVT-64 at its own size on the preset's scene
models:
  autobot_ego: {configs: [presets/cpu.yaml]}
  autobot_joint: {configs: [presets/cpu.yaml]}
  hivt64: {overrides: [data.max_agents=8, data.max_polylines=64, optim.warmup_steps=50]}
overrides:
  - data.batch_size=32
  - trainer.limit_val_batches=10   # 640 validation scenarios per check: the curve, not the result
  - trainer.log_every_n_steps=10
defaults:
  task: motion
  init_decoder: true             # fine-tuning starts from the whole pretrained model (the authors' code)
runs:
  - model: [autobot_ego, autobot_joint, hivt64]
    init: [scratch, rmp]
  - model: autobot_ego             # the labelled equal-fine-tuning-budget column, one backbone
    init: scratch_ft
evaluate:
  split: test
  scored: model
report:
  metrics: [argoverse/min_ade, nuscenes/min_ade, argoverse/min_fde, argoverse/mr, argoverse/brier_min_fde]
  figure: bars
  figure_metric: nuscenes/min_ade
  references:
    - {label: "vs scratch (equal total budget)", set: {init: scratch}}
    - {label: "vs scratch (fine-tuning budget only)", set: {init: scratch_ft}}
estimate: >
  21 runs, 9 pretrainings: about 5 h 15 min (per seed 27 min AutoBot-Ego, 36 min AutoBot-Joint,
  42 min HiVT-64); over sittings per backbone with --only 'hivt64-*' etc.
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
    autobot_ego: {overrides: [model.hidden_dim=32, model.num_heads=4, model.feedforward_dim=64]}
    autobot_joint: {overrides: [model.hidden_dim=32, model.num_heads=4, model.feedforward_dim=64]}
    hivt64: {overrides: [model.num_heads=4, model.num_temporal_layers=1, model.num_global_layers=1, data.max_agents=6,
                         data.max_polylines=16]}
