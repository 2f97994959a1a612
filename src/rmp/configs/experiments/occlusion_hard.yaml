# Occlusion where the history is really missing: every agent set is read against constant velocity
# from the shown cells (the model's information), on hard subsets, over several observers per test
# window, for the anchored AutoBot-Joint and the published AutoBots head (positions directly, no anchor).
# Needs labels first (exact line of sight; the test split from 8 observers, about 2 min in all):
#   rmp label-occlusion data/sumo/train; rmp label-occlusion data/sumo/val
#   rmp label-occlusion data/sumo/test --observers 8
#   rmp experiment occlusion_hard [--report | --quick]
study: occlusion_hard
title: "Occlusion on hard cases (AutoBot-Joint, SUMO): anchored and published heads, scratch vs RMP, several observers"
description: >
  The RMP paper's occlusion setting: a model trained on full bird's-eye histories (`motion`) and
  evaluated with the history cells its ego could not see hidden; and the same models trained under the
  occlusion mask (`occlusion`). Two output heads: the anchored one of this framework (offsets from
  constant velocity of the shown cells) and the published AutoBots head (`unanchored`: scene-frame
  positions directly, which has to find every agent's place from its context), each from scratch and
  after RMP pretraining (pointwise 75 %, loss on all cells, the whole pretrained network fine-tuned,
  as the RMP code loads its checkpoint). Every test window is seen from 8 observers (the recording
  vehicle and up to 7 other vehicles valid over the window), each view scored on the agents it hides.
  The reference is constant velocity from the shown cells only (the model's information); the
  simulator's stored velocity at the last shown cell, which no model reads, is an upper reference.
data: data/sumo
seeds: [0, 1, 2]
budget:                          # steps of 32 scenarios; scratch: 800
  unit: steps
  pretrain: 400
  finetune: 400
  validate_every: 100
models:
  autobot_joint: {configs: [presets/cpu.yaml]}
overrides: [data.batch_size=32, trainer.limit_val_batches=10, trainer.log_every_n_steps=10]
defaults:
  model: autobot_joint
  init_decoder: true             # the RMP code fine-tunes the whole pretrained network
runs:
  # first the paper's setting: trained on full histories, the published head, then the anchored one
  - task: motion
    anchor: [false, true]
    init: [scratch, rmp]
  - task: occlusion
    anchor: [false, true]
    init: [scratch, rmp]
evaluate:
  split: test
  task: occlusion
  scored: occluded_subsets
report:
  metrics: [argoverse/min_ade, nuscenes/min_ade, argoverse/min_fde, argoverse/mr, argoverse/brier_min_fde]
  figure: bars
  figure_metric: nuscenes/min_ade
  references:
    - {label: "vs scratch (equal total budget)", set: {init: scratch}}
    - {label: "vs the anchored head of the same recipe", set: {anchor: true}}
    - {label: "vs the same recipe never shown an occlusion mask", set: {task: motion}}
  goals:                         # what the study was run to show, read off the results in the report
    - {label: "the paper's claim: RMP rescues the published head trained on full histories, 5+ hidden steps",
       row: {task: motion, anchor: false, init: rmp}, reference: {init: scratch}, subset: hidden_5,
       metric: nuscenes/min_ade, at_most: -30}
    - {label: "how much RMP adds to the anchored head trained on full histories, 5+ hidden steps",
       row: {task: motion, anchor: true, init: rmp}, reference: {init: scratch}, subset: hidden_5,
       metric: nuscenes/min_ade, at_most: 0, apart: false}
    - {label: "how much RMP adds to the anchored head trained under occlusion, 5+ hidden steps",
       row: {task: occlusion, anchor: true, init: rmp}, reference: {init: scratch}, subset: hidden_5,
       metric: nuscenes/min_ade, at_most: 0, apart: false}
estimate: >
  8 runs and 2 pretrainings a seed (24 runs, 6 pretrainings): AutoBot-Joint on the CPU preset takes
  about 0.8 s a task step and 1.3 s a pretraining step with the cores idle (11 min a scratch run,
  9 + 5 min pretraining + fine-tuning), plus about 1-2 min of evaluation a run over the 8 views of the
  windows that hide a scored agent: about 1 h 40 min a seed, 5 h in all.
quick:
  seeds: [0]
  budget: {pretrain: 2, finetune: 2, validate_every: 2}
  overrides: [data.workers=0, data.max_agents=6, data.max_polylines=16, data.batch_size=16, data.eval_batch_size=32,
              trainer.limit_val_batches=1, trainer.log_every_n_steps=1, optim.warmup_steps=2]
  models:
    autobot_joint: {overrides: [model.hidden_dim=32, model.num_heads=4, model.feedforward_dim=64]}
