# Argoverse 2 motion forecasting: 50 + 60 steps at 10 Hz; `rmp data convert argoverse2 IN data/argoverse2`.
data:
  root: data/argoverse2
  batch_size: 32
  eval_batch_size: 64
  max_agents: 16
  max_polylines: 128
  workers: 2
eval:
  convention: argoverse
  agents: scored
