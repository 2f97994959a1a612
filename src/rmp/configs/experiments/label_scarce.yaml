# Label-scarce regime: pretrain once per seed on a large pool of windows that the task stage never
# sees, then fine-tune on the first 50 / 200 / 1,000 / 5,000 / 20,000 training windows of data/sumo;
# scratch on the same windows, for RMP's total budget and to its own plateau. Plus a mask ablation
# at 1,000 windows.
# Data (once each; the pool has another seed than data/sumo, so no window is shared):
#   rmp data sumo data/sumo
#   rmp data sumo data/sumo-pool --train-windows 100000 --val-windows 3000 --test-windows 100 --seed 7
#   rmp experiment label_scarce [--report | --quick]
study: label_scarce
title: "Label-scarce SUMO (AutoBot-Ego): pretraining on a 100,000-window pool, the task stage on 50-20,000 windows"
description: >
  Where pretraining may pay: the task stage has few windows, the pretraining many more. RMP
  pretrains on `data/sumo-pool` (100,000 training windows simulated with another seed than
  `data/sumo`, read as unlabelled data: the pretraining reconstructs masked cells, no task mask),
  once per seed, and that pretraining serves every window count. The task stage (fine-tuning with a
  fresh decoder, scratch, scratch to its own plateau) reads 50, 200, 1,000, 5,000 or 20,000 training
  windows of `data/sumo` (`data.limit_train` with `data.limit_order=spread`: the first N of one fixed
  permutation, so each set is spread over all six networks, the smaller sets lie inside the larger
  and every init and seed sees the same windows) and is tested on its 3,000 test windows. Every stage
  trains to its plateau (10 validations of 100 steps on 1,600 validation windows without improvement,
  at most 6,000 steps: the impatient rule of 5 x 50 steps on 640 windows stopped a 20,000-window
  scratch run long before its plateau, see `label_curve_long`);
  `scratch` trains for the steps x batch of the same-seed RMP run (pretraining + fine-tuning: many
  epochs on 200 windows), `scratch (own plateau)` to its plateau, the reference that does not
  overtrain. The fine-tuning recipe (the pretrained encoder at 0.1 x the learning
  rate, held for the decoder's first 300 steps, both) is compared at 200 windows on seed 0, the pretrained decoder transferred instead of a fresh one at 50 and 200; and scratch_plateau and RMP with a task stage that halves its learning rate on plateaus (`-lrplateau`) at 200 and 20,000, and RMP from a pretraining that does so (`-prelrplateau`) at 50, 200 and 1,000; scratch_plateau and RMP with a moving average of the task stage's weights (`-ema0.995`) at 50 and 200. The mask ablation pretrains with a suffix (50 %) and long-patch (50 %) mask beside the
  default pointwise 75 % and fine-tunes each on 1,000 windows (and, seed 0, on 50 and 200).
data: data/sumo
pretrain_data: data/sumo-pool
seeds: [0, 1, 2]
budget:                          # steps of 32 scenarios, every stage to its plateau
  plateau: {patience: 10, max_steps: 6000, min_delta: 0.0}
  validate_every: 100            # 200 windows are 6 batches: a validation every 20 epochs of 5 batches
models:
  autobot_ego: {configs: [presets/cpu.yaml]}
overrides: [data.batch_size=32, data.limit_order=spread, trainer.limit_val_batches=25, trainer.log_every_n_steps=10]
defaults:
  model: autobot_ego
  init_decoder: false            # a fresh decoder: the better recipe of the motion study
runs:
  - windows: [50, 200, 1000, 5000, 20000]   # 50: below the issue's smallest set, where labels are scarcest
    init: [scratch, scratch_plateau, rmp]
  # the mask ablation at 1,000 windows (pointwise 75 %, the default, is the grid above's RMP row)
  - windows: 1000
    init: rmp
    profile: [suffix, long_patch]
    ratio: 0.5
  # and where labels are fewest (seed 0): the same pretrainings serve these
  - windows: [50, 200]
    init: rmp
    seed: 0
    profile: [suffix, long_patch]
    ratio: 0.5
  # the fine-tuning recipe of a pretrained start, compared on validation at 200 windows (seed 0): the
  # encoder at a tenth of the learning rate, held at 0 for 300 steps while the fresh decoder warms up, both
  - windows: 200
    init: rmp
    seed: 0
    encoder_lr: [1.0, 0.1]
    encoder_warmup: [0, 300]
  # and the pretrained decoder transferred with the encoders (the pretraining decoded every cell,
  # the future ones too) instead of a fresh one, where labels are fewest
  - windows: [50, 200]
    init: rmp
    seed: 0
    init_decoder: true
  # at 50 windows the transferred decoder was the best pretrained start of seed 0 (0.813 against
  # scratch's own plateau 0.846 +- 0.024): the other two seeds, so its row reads as mean +- std
  - windows: 50
    init: rmp
    seed: [1, 2]
    init_decoder: true
  # a plateau that anneals: the cosine of the other rows spans the 6,000-step cap, so a stage stopped
  # on its plateau at 2,000-3,000 steps stopped at over half the peak rate; here the task stage halves
  # its rate after every 3 validations without improvement (the stop comes after 10, at 1/8 of it)
  - windows: [200, 20000]
    init: [scratch_plateau, rmp]
    seed: 0
    schedule: plateau
  # a pretraining that anneals too: the default pretrainings stopped on their plateau at high learning
  # rate (best validation at steps 1,700 / 500 / 200 for seeds 0 / 1 / 2), so their "plateau" may be the
  # noise of a large step; this one halves its rate after every 3 validations without improvement
  - windows: [50, 200, 1000]
    init: rmp
    seed: 0
    pretrain_schedule: plateau
  # a moving average of the task stage's weights (EMA 0.995: about the last 200 steps), which the
  # validation, the stopping rule and the evaluated checkpoint read: the cure for the 0.05-0.1 m swings
  # of validation minADE from one check to the next at a high learning rate
  - windows: [50, 200]
    init: [scratch_plateau, rmp]
    seed: 0
    ema: 0.995
evaluate:
  split: test
  scored: model
report:
  metrics: [argoverse/min_ade, nuscenes/min_ade, argoverse/min_fde, argoverse/mr, argoverse/brier_min_fde]
  figure: lines
  figure_x: windows
  figure_metric: nuscenes/min_ade
  references:
    - {label: "vs scratch (equal total budget)", set: {init: scratch}}
    - {label: "vs scratch (own plateau)", set: {init: scratch_plateau}}
  goals:                         # what the study was run to show, read off the results in the report
    - {label: "scratch is label-limited: at 200 windows, at its own plateau, worse than at 20,000",
       row: {init: scratch_plateau, windows: 200}, reference: {windows: 20000}, metric: nuscenes/min_ade, at_least: 15}
    - {label: "RMP beats scratch at its own plateau where labels are fewest",
       row: {init: rmp, windows: 50}, reference: {init: scratch_plateau}, metric: nuscenes/min_ade, at_most: -5}
    - {label: "RMP beats scratch at its own plateau at the issue's smallest set",
       row: {init: rmp, windows: 200}, reference: {init: scratch_plateau}, metric: nuscenes/min_ade, at_most: -5}
    - {label: "RMP beats scratch of equal total compute at the issue's smallest set",
       row: {init: rmp, windows: 200}, reference: {init: scratch}, metric: nuscenes/min_ade, at_most: -5}
estimate: >
  Data first: `rmp data sumo data/sumo` (if not there) and `rmp data sumo data/sumo-pool --train-windows
  100000 --val-windows 3000 --test-windows 100 --seed 7` (103,100 windows, 5.7 GB: 29 min on one
  worker beside a training, 59 windows/s). 71 runs, 10 pretrainings (3 masks x 3 seeds, and the annealed one). Measured on an
  AMD EPYC (fp32, batch 32, CPU preset, one thread a run beside another training: two one-thread runs
  side by side are the better use of 2 cores): a pretraining step costs 1.7 s with its share of
  validation (every row of 1,600 windows decoded every 100 steps; seed 0 reached its plateau at 2,700
  steps in 75 min), a task step 0.39 s with its validation (about 20 s for 1,600 windows). At the caps
  a pretraining is about 2.8 h, a fine-tuning or scratch_plateau run at most 40 min (on 200-1,000
  windows they stop on their plateau after 1,700-4,500 steps: 10-30 min), a scratch run (RMP's
  pretraining + fine-tuning steps) up to 1.3 h; in all about 48 CPU-hours, about 24 h on 2 cores. Every
  finished stage is committed (results/label_scarce/stages), so the study runs over several sessions.
quick:
  seeds: [0]
  budget: {plateau: {patience: 1, max_steps: 4}, validate_every: 2}
  overrides: [data.workers=0, data.max_agents=6, data.max_polylines=16, data.batch_size=16, data.eval_batch_size=32,
              trainer.limit_val_batches=1, trainer.log_every_n_steps=1, optim.warmup_steps=2]
  models:
    autobot_ego: {overrides: [model.hidden_dim=32, model.num_heads=4, model.feedforward_dim=64]}
  runs:                          # window counts that fit a tiny data set (the synthetic one holds 96)
    - windows: [48]
      init: [scratch, scratch_plateau, rmp]
    - windows: 48
      init: rmp
      profile: [suffix, long_patch]
      ratio: 0.5
