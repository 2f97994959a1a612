# The label curve again, to a patient plateau: `label_curve` stops each point after 5 validations of
# 50 steps (on 640 validation windows) without improvement, the rule label_scarce and transfer use,
# and that rule stopped the 20,000-window v1 run at 1,000 steps (0.780 minADE_6 nuSc) while scratch on
# the same windows keeps improving to 0.716 at about 3,300 fixed-budget steps (the motion study's
# curves). Here a point stops after 10 validations of 100 steps on 1,600 windows, at most 6,000 steps.
# Data: as label_curve.
#   rmp experiment label_curve_long [--report | --quick]
study: label_curve_long
title: "Does scratch need labels? AutoBot-Ego from scratch to a patient plateau on 50-20,000 windows, SUMO v1 and v2"
description: >
  Pretraining can only supply what labels would: if scratch on 200 windows scores as well as on
  20,000, a label-scarce study has nothing to show. Each point trains AutoBot-Ego (CPU preset) from
  scratch to its own plateau (10 validations of 100 steps on 1,600 validation windows without
  improvement, at most 6,000 steps; `label_curve` is the same curve under the impatient rule of
  label_scarce and transfer, 5 validations of 50 steps on 640 windows)
  on the first 50, 200, 1,000, 5,000 or 20,000 training windows (`data.limit_order=spread`: one fixed
  permutation, spread over all six networks) and is tested on the benchmark's 3,000 test windows.
  `sumo` is the benchmark as it always was (v1: 2 s history + 3 s future, SUMO's default driver of
  each vehicle type); `sumo_v2` is harder in the ways real data is (a driver of its own per motor
  vehicle and bicycle, with car-following and lane-changing parameters drawn per driver; twice the
  bicycles and pedestrians; the 6 s horizon of nuScenes and Argoverse 2); `sumo_v2_3s` is v2 at v1's
  3 s horizon, at the ends of the curve, to tell the drivers from the horizon. The references read every
  point against the 20,000-window point of the same benchmark: the label-limited regime the
  label-scarce study needs is a gap of at least 15 % at 200 windows (50 windows: a batch and a half,
  the set shrunk further where 200 are not label-limited).
data: data/{benchmark}
seeds: [0, 1, 2]
budget:                          # patient: 10 validations of 100 steps on 1,600 windows without improvement
  plateau: {patience: 10, max_steps: 6000, min_delta: 0.0}
  validate_every: 100
models:
  autobot_ego: {configs: [presets/cpu.yaml]}
overrides: [data.batch_size=32, data.limit_order=spread, trainer.limit_val_batches=25, trainer.log_every_n_steps=10]
defaults:
  model: autobot_ego
runs:
  - benchmark: [sumo, sumo_v2]
    windows: [50, 200, 1000, 5000, 20000]
    init: scratch_plateau
  # which change of v2 matters: its drivers and demand at v1's 3 s horizon, the ends of the curve
  - benchmark: sumo_v2_3s
    windows: [200, 20000]
    init: scratch_plateau
evaluate:
  split: test
  scored: model
report:
  metrics: [argoverse/min_ade, nuscenes/min_ade, argoverse/min_fde, argoverse/mr, argoverse/brier_min_fde]
  figure: lines
  figure_x: windows
  figure_metric: nuscenes/min_ade
  references:
    - {label: "vs 20,000 windows (same benchmark)", set: {windows: 20000}}
estimate: >
  As label_curve's data. 36 runs of at most 6,000 steps (one thread: about 0.36 s a v1 step and 0.68 s
  a v2 step, a validation of 25 batches about 10 s): a run at the cap takes 40-75 min, so the study is
  about a day on one core; run the ends of the curve first (`--only '*-w200-*' '*-w20000-*'`).
quick:
  seeds: [0]
  budget: {plateau: {patience: 1, max_steps: 4}, validate_every: 2}
  overrides: [data.workers=0, data.max_agents=6, data.max_polylines=16, data.batch_size=16, data.eval_batch_size=32,
              trainer.limit_val_batches=1, trainer.log_every_n_steps=1, optim.warmup_steps=2]
  models:
    autobot_ego: {overrides: [model.hidden_dim=32, model.num_heads=4, model.feedforward_dim=64]}
  runs:                          # window counts that fit the tiny quick data set
    - benchmark: [sumo, sumo_v2]
      windows: [16, 48]
      init: scratch_plateau
