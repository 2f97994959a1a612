# Transfer to a held-out road network: pretrain on five SUMO networks, fine-tune and test on the
# sixth (grid, then rilsa) with 500 or 2,000 of its windows; scratch sees the held-out network only.
# Data (once each; seeds other than data/sumo's):
#   rmp data sumo data/sumo-transfer/grid --networks grid --train-windows 3000 --val-windows 1000 --test-windows 3000 --seed 11
#   rmp data sumo data/sumo-transfer/rilsa --networks rilsa --train-windows 3000 --val-windows 1000 --test-windows 3000 --seed 11
#   rmp data sumo data/sumo-transfer/without-grid --networks spider,rand,braunschweig,a10,rilsa --train-windows 20000 --val-windows 3000 --test-windows 100 --seed 13
#   rmp data sumo data/sumo-transfer/without-rilsa --networks grid,spider,rand,braunschweig,a10 --train-windows 20000 --val-windows 3000 --test-windows 100 --seed 13
#   rmp experiment transfer [--report | --quick]
study: transfer
title: "Transfer to a held-out SUMO network (AutoBot-Ego): pretraining on five networks, 500 or 2,000 windows of the sixth"
description: >
  Does pretraining on other road networks help on one the task stage has few windows of? For each
  held-out network (`grid`: generated grids; `rilsa`: the RiLSA junction shipped with SUMO) RMP
  pretrains on `data/sumo-transfer/without-NETWORK` (20,000 windows of the other five networks),
  once per network and seed; the task stage (fine-tuning with a fresh decoder, scratch, scratch to
  its own plateau) reads the first 500 or 2,000 training windows of `data/sumo-transfer/NETWORK`
  (that network only: half of one simulation run, or two runs) and is tested on its 3,000 test
  windows, so no run sees the test network except through its own task windows. Every stage trains
  to its plateau (10 validations of 100 steps on 1,600 validation windows without improvement,
  at most 6,000 steps: the impatient rule of 5 x 50 steps on 640 windows stopped a 20,000-window
  scratch run long before its plateau, see `label_curve_long`); `scratch`
  trains for the steps x batch of the same-seed RMP run, `scratch (own plateau)` to its plateau.
data: data/sumo-transfer/{network}
pretrain_data: data/sumo-transfer/without-{network}
seeds: [0, 1, 2]
budget:                          # steps of 32 scenarios, every stage to its plateau
  plateau: {patience: 10, max_steps: 6000, min_delta: 0.0}
  validate_every: 100
models:
  autobot_ego: {configs: [presets/cpu.yaml]}
overrides: [data.batch_size=32, data.limit_order=spread, trainer.limit_val_batches=25, trainer.log_every_n_steps=10]
defaults:
  model: autobot_ego
  init_decoder: false            # a fresh decoder: the better recipe of the motion study
runs:
  - network: [grid, rilsa]
    windows: [500, 2000]
    init: [scratch, scratch_plateau, rmp]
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
    - {label: "RMP from the other networks beats scratch at its own plateau on a new network's fewest windows",
       row: {init: rmp, windows: 500}, reference: {init: scratch_plateau}, metric: nuscenes/min_ade, at_most: -5}
    - {label: "RMP from the other networks beats scratch of equal total compute on a new network's fewest windows",
       row: {init: rmp, windows: 500}, reference: {init: scratch}, metric: nuscenes/min_ade, at_most: -5}
estimate: >
  Data first (about 60,000 windows: about 8 min on one worker at 130 windows/s, about 3.6 GB):
  `rmp data sumo data/sumo-transfer/grid --networks grid --train-windows 3000 --val-windows 1000
  --test-windows 3000 --seed 11`, the same for rilsa (`data/sumo-transfer/rilsa --networks rilsa`),
  `rmp data sumo data/sumo-transfer/without-grid --networks spider,rand,braunschweig,a10,rilsa
  --train-windows 20000 --val-windows 3000 --test-windows 100 --seed 13` and `rmp data sumo
  data/sumo-transfer/without-rilsa --networks grid,spider,rand,braunschweig,a10 --train-windows 20000
  --val-windows 3000 --test-windows 100 --seed 13`. 36 runs, 6 pretrainings (2 networks x 3 seeds).
  Measured in label_scarce (the same model, batch and validation; AMD EPYC, fp32, one thread a run
  beside another training, the better use of 2 cores): a pretraining step costs 1.7 s with its share
  of validation (every row of 1,600 windows decoded every 100 steps), a task step 0.39 s. A pretraining
  to its plateau took 2,700 steps there (75 min; at the 6,000-step cap 2.8 h), a task stage on
  200-1,000 windows 1,700-4,500 steps (11-30 min; 39 min at the cap); a scratch run takes RMP's
  pretraining + fine-tuning steps (up to 12,000: 78 min). A network and seed (1 pretraining, 2
  fine-tunings, 2 scratch_plateau and 2 scratch runs) is about 4-8 h on one thread; the study
  (6 of them) about 12-24 h on 2 otherwise idle cores.
quick:
  seeds: [0]
  budget: {plateau: {patience: 1, max_steps: 4}, validate_every: 2}
  overrides: [data.workers=0, data.max_agents=6, data.max_polylines=16, data.batch_size=16, data.eval_batch_size=32,
              trainer.limit_val_batches=1, trainer.log_every_n_steps=1, optim.warmup_steps=2]
  models:
    autobot_ego: {overrides: [model.hidden_dim=32, model.num_heads=4, model.feedforward_dim=64]}
  runs:                          # window counts that fit a tiny data set (the synthetic one holds 96)
    - network: [grid, rilsa]
      windows: [48]
      init: [scratch, scratch_plateau, rmp]
