config:
  stage: scratch
  seed: 0
  run_dir: runs/experiments/transfer/autobot_ego-motion-scratch-w2000-net_grid-seed0/scratch
  data:
    root: data/sumo-transfer/grid
    batch_size: 32
    eval_batch_size: 64
    max_agents: 8
    max_polylines: 64
    workers: 2
    limit_train: 2000
    limit_order: spread
  model:
    name: autobot_ego
    num_modes: 6
    hidden_dim: 64
    num_heads: 4
    num_encoder_blocks: 2
    temporal_layers: 1
    time_encoding_every_layer: true
    num_decoder_blocks: 2
    decoder_seeds: step_mode
    causal_decoder: true
    probability_attends_map: true
    feedforward_dim: 192
    dropout: 0.0
  mask:
    task: motion
    profile: pointwise
    ratio: 0.75
    patch_seconds:
    - 0.5
    - 1.0
    target_policy: hidden
    always_show_ego: false
    hide_out_of_view: true
  loss:
    name: autobot
    kl_weight: 20.0
    entropy_weight: 0.0
    entropy_target: gaussians
    ade_fde_weight: 100.0
    likelihood: gaussian
    agent_reduction: mean
  optim:
    lr: 0.001
    adam_eps: 0.0001
    weight_decay: 0.0
    grad_clip: 5.0
    schedule: cosine
    warmup_steps: 50
    min_lr_ratio: 0.01
    plateau_factor: null
    plateau_patience: null
    ema_decay: null
    milestones:
    - 5
    - 10
    - 15
    - 20
    gamma: 0.5
  trainer:
    max_epochs: -1
    max_time: null
    precision: auto
    accelerator: auto
    logger: tensorboard
    devices: 1
    num_nodes: 1
    strategy: auto
    limit_train_batches: 50
    limit_val_batches: 25
    log_every_n_steps: 10
    enable_progress_bar: false
    val_check_interval: 1.0
    early_stopping: null
    enable_model_summary: false
    max_steps: 5400
    check_val_every_n_epoch: 2
  eval:
    convention: argoverse
    agents: focal
    miss_threshold: 2.0
  pretrain:
    decode_rows: null
  finetune:
    pretrained: null
    init_decoder: false
    freeze_encoder: false
    encoder_lr_scale: 1.0
    encoder_warmup_steps: 0
time_step: 0.1
history_steps: 20
future_steps: 30
