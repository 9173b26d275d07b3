env: visual_cube
method: scaffolder
size: large
logdir: /tmp/window/visual_cube/out/visual_cube/runs/scaffolder
run:
  steps: 1000000
  num_envs: 256
  train_ratio: 16.0
  replay_size: 500000
  expl_until: 0
  eval_every: 15000
  eval_episodes: 15
  eval_initial: true
  save_every: 0.0
  save_every_steps: 0
  chunk_steps: 4096
  max_nonfinite_streak: 10
  seeds:
  - 0
  - 1
  video: false
  video_fps: 20
  memory_fraction: 0.9
  devices: 0
  env_devices: 1
agent:
  method:
    name: scaffolder
    arch: dual
    enc_keys: target
    full_enc_keys: full
    dec_keys: full
    full_dec_keys: full
    pred_embed: true
    train_policy_in_full_wm: true
    critic_inputs:
    - deter
    - stoch
    - full_deter
    - full_stoch
    full_policy_rollout_every: 1
    model_opt_shared: true
    bc_weight: 0.0
    guided_keep_until: null
    eval_obs: target
  size: large
  rssm:
    deter: 2048
    units: 768
    stoch: 32
    classes: 32
    unimix: 0.01
    action_clip: 1.0
    unroll: 1
    hoist_weight_grads: true
  encoder:
    mlp_layers: 5
    mlp_units: 1024
    cnn_depth: 64
    minres: 4
    symlog_inputs: true
  decoder:
    mlp_layers: 5
    mlp_units: 1024
    cnn_depth: 64
    minres: 4
  reward_head:
    layers: 4
    units: 768
    norm: true
    outscale: 0.0
    bins: 255
  cont_head:
    layers: 4
    units: 768
    norm: true
    outscale: 1.0
    bins: 255
  embed_head:
    layers: 4
    units: 768
    norm: false
    outscale: 1.0
    bins: 255
  actor:
    layers: 4
    units: 768
    outscale: 1.0
    minstd: 0.1
    maxstd: 1.0
    unimix: 0.01
    entropy: 0.0003
    grad: auto
  critic:
    layers: 4
    units: 768
    outscale: 0.0
    bins: 255
    slowreg: 1.0
    slow_fraction: 0.02
    slow_update_every: 1
  model_opt:
    lr: 0.0001
    eps: 1.0e-08
    clip: 1000.0
  actor_opt:
    lr: 3.0e-05
    eps: 1.0e-05
    clip: 100.0
  critic_opt:
    lr: 3.0e-05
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
  horizon: 333
  return_lambda: 0.95
  imag_horizon: 15
  imag_unroll: 1
  imag_fused: true
  batch_size: 16
  batch_length: 64
  budget: 1000000
  precision: bfloat16
  ignore_keys:
  - sim_state
  td_probe: false
task:
  touch_regions: 92
  episode_length: 100
  solver_iterations: 10
  ls_iterations: 10
  max_contact_points: 40
  reset_bank_size: 4096
  reset_bank_seed: 0
  image_size: 64
  render_cameras: true
