# Conditional prediction where the ego's plan matters: SUMO egos that lead or cross other agents and
# plans that leave constant velocity (scripted braking, stops, lane changes), scored on the agents the
# ego influences apart from the rest, with the RMP paper's convention beside the honest one.
# Needs its own data first (the interacting egos, about 2-3 min):
#   rmp data sumo data/sumo-interacting --ego interacting
#   rmp experiment conditional_ego [--report | --quick]
study: conditional_ego
title: "Conditional prediction with interacting egos (AutoBot-Joint, SUMO): influenced agents, scratch vs RMP"
description: >
  The SUMO benchmark simulated with `--ego interacting`: each window's ego leads an agent in its lane
  (within 30 m) or crosses or merges with another agent's future path, and its future often leaves
  constant velocity (scripted braking, stops and lane changes the followers react to in the
  simulation). `conditional` runs see the ego's planned future, `motion` runs of the same network do
  not; both are scored on the same agents (every agent with a future except the ego, in samples whose
  ego is not the focal agent) and on the agents the ego influences: its in-lane followers within 30 m
  and the agents whose true future path passes within 10 m of the ego's. The network reads the ego's
  given cell at each decoded step (`model.plan_queries`, zero under motion prediction), besides its
  encoded track. RMP pretrains once per seed (pointwise 75 %, loss on all cells) and fine-tunes the
  whole network for either task. The reference is constant velocity from the shown cells; the RMP
  paper's convention (every step of every agent, the given ego included, given cells exact) is
  reported beside the honest one for reading against the paper's table only.
data: data/sumo-interacting
seeds: [0, 1, 2]
budget:                          # steps of 32 scenarios; scratch: 800
  unit: steps
  pretrain: 400
  finetune: 400
  validate_every: 100
models:
  autobot_joint: {configs: [presets/cpu.yaml], overrides: [model.plan_queries=true]}
overrides: [data.batch_size=32, trainer.limit_val_batches=10, trainer.log_every_n_steps=10]
defaults:
  model: autobot_joint
  init_decoder: true
runs:
  - task: [conditional, motion]
    init: [scratch, rmp]
evaluate:
  split: test
  scored: conditional_subsets
report:
  metrics: [argoverse/min_ade, nuscenes/min_ade, argoverse/min_fde, argoverse/mr, argoverse/brier_min_fde, argoverse/joint_min_ade]
  figure: bars
  figure_metric: nuscenes/min_ade
  references:
    - {label: "vs the same recipe without the ego's plan", set: {task: motion}}
    - {label: "vs scratch (equal total budget)", set: {init: scratch}}
  goals:                         # what the study was run to show, read off the results in the report
    - {label: "the ego's plan cuts scratch's error on the agents it influences",
       row: {task: conditional, init: scratch}, reference: {task: motion}, subset: influenced, metric: nuscenes/min_ade,
       at_most: -10}
    - {label: "RMP + fine-tune beats scratch on the conditional task",
       row: {task: conditional, init: rmp}, reference: {init: scratch}, metric: nuscenes/min_ade, at_most: -5}
    - {label: "RMP + fine-tune beats scratch on the conditional task, influenced agents",
       row: {task: conditional, init: rmp}, reference: {init: scratch}, subset: influenced, metric: nuscenes/min_ade,
       at_most: -5}
notes: >
  Can the data carry it? A learning-free check before any training (`python benchmarks/conditional_rule.py
  ROOT`, 1,000 test windows of a small benchmark simulated for the check, 2026-12-24): constant velocity
  predicts every agent, and a rule that knows the ego's true future moves each in-lane follower by the
  ego's deviation from constant velocity 0.5 s later. With `--ego interacting` the rule cuts ADE on
  the 1,039 followers by 15.9 % (1.795 to 1.509 m), on the 2,722 influenced agents by 6.7 % and on
  the whole conditional set (7,431 agents) by 3.1 %; with random egos no follower is stored and the
  rule changes nothing (constant velocity ADE 0.684 on 8,564 agents). On the study's own test split
  (`python benchmarks/conditional_rule.py data/sumo-interacting --split test`, 3,000 windows,
  2026-12-25) the rule cuts ADE by 14.0 % on the 3,486 followers (1.604 to 1.380 m), by 8.2 % on the
  7,893 agents whose path passes near the ego's, by 5.5 % on the 8,929 influenced agents (1.590 to
  1.502 m) and by 2.4 % on all 26,585; on the 8 agents a window that the CPU preset keeps
  (`--max-agents 8`: the 16,643 agents the models are scored on) by 14.2 % on the 3,329 followers,
  6.1 % on the 7,844 influenced agents and 3.4 % on all. So the plan is worth something to the influenced agents here,
  and little to the set as a whole.
estimate: >
  4 runs and 1 pretraining a seed (12 runs, 3 pretrainings): AutoBot-Joint on the CPU preset takes
  about 0.8 s a task step and 1.3 s a pretraining step with the cores idle (11 min a scratch run,
  9 + 5 min pretraining + fine-tuning), plus about 1 min of evaluation a run: about 45 min a seed,
  2 h 20 min in all.
quick:
  seeds: [0]
  budget: {pretrain: 2, finetune: 2, validate_every: 2}
  overrides: [data.workers=0, data.max_agents=6, data.max_polylines=16, data.batch_size=16, data.eval_batch_size=32,
              trainer.limit_val_batches=1, trainer.log_every_n_steps=1, optim.warmup_steps=2]
  models:
    autobot_joint: {overrides: [model.hidden_dim=32, model.num_heads=4, model.feedforward_dim=64]}
