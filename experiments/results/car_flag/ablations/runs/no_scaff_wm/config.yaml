env: car_flag
method: no_scaff_wm
size: debug
logdir: /work/scratch/abl/no_scaff_wm/runs/no_scaff_wm
run:
  steps: 20000
  num_envs: 8
  train_ratio: 64.0
  replay_size: 100000
  expl_until: 0
  eval_every: 10000
  eval_episodes: 32
  eval_initial: true
  save_every: 60.0
  save_every_steps: 0
  chunk_steps: 1024
  max_nonfinite_streak: 10
  seeds:
  - 0
  - 1
  - 2
  - 3
  video: true
  video_fps: 20
  memory_fraction: 0.9
  devices: 0
  env_devices: 1
  wandb: ''
agent:
  method:
    name: no_scaff_wm
    arch: dual
    enc_keys: target
    full_enc_keys: full
    dec_keys: full
    full_dec_keys: full
    pred_embed: true
    train_policy_in_full_wm: false
    critic_inputs:
    - deter
    - stoch
    full_policy_rollout_every: 1
    model_opt_shared: true
    bc_weight: 0.0
    guided_keep_until: null
    eval_obs: target
  size: debug
  rssm:
    deter: 32
    units: 32
    stoch: 4
    classes: 4
    unimix: 0.01
    action_clip: 1.0
    unroll: 0
    hoist_weight_grads: true
  encoder:
    mlp_layers: 2
    mlp_units: 32
    cnn_depth: 4
    minres: 4
    symlog_inputs: true
  decoder:
    mlp_layers: 2
    mlp_units: 32
    cnn_depth: 4
    minres: 4
  reward_head:
    layers: 1
    units: 32
    norm: true
    outscale: 0.0
    bins: 255
  cont_head:
    layers: 1
    units: 32
    norm: true
    outscale: 1.0
    bins: 255
  embed_head:
    layers: 1
    units: 32
    norm: false
    outscale: 1.0
    bins: 255
  actor:
    layers: 1
    units: 32
    outscale: 1.0
    minstd: 0.1
    maxstd: 1.0
    unimix: 0.01
    entropy: 0.0003
    grad: auto
  critic:
    layers: 1
    units: 32
    outscale: 0.0
    bins: 255
    slowreg: 1.0
    slow_fraction: 0.02
    slow_update_every: 1
  model_opt:
    lr: 0.001
    eps: 1.0e-08
    clip: 1000.0
  actor_opt:
    lr: 0.0001
    eps: 1.0e-05
    clip: 100.0
  critic_opt:
    lr: 0.0001
    eps: 1.0e-05
    clip: 100.0
  loss_scales:
    dyn: 0.5
    rep: 0.1
    image: 1.0
    vector: 1.0
    reward: 1.0
    cont: 1.0
    embed: 1.0
    actor: 1.0
    critic: 1.0
  dyn_free: 1.0
  rep_free: 1.0
  retnorm:
    decay: 0.99
    max: 1.0
    perclo: 5.0
    perchi: 95.0
  horizon: 50
  return_lambda: 0.95
  imag_horizon: 15
  imag_unroll: 0
  imag_fused: true
  batch_size: 4
  batch_length: 16
  budget: 20000
  precision: float32
  ignore_keys:
  - sim_state
  td_probe: false
task:
  episode_length: 160
