# QMIX defaults for MPEv2 guard (paper appendix "Hyperparameters" and the authors'
# reference configs, which differ from it in places).
# Keys are QMIXConfig attribute names; `mlp` / `attention` override `common` per backbone.
# tests/test_configs.py checks that every key is a QMIXConfig attribute and that `common`
# equals QMIXConfig's code defaults except the per-env keys (epsilon, num_envs_per_env_runner).
budget:
  total_env_steps: 3000000  # training budget per run (paper: 3M env steps)
  test_interval: 20000  # env steps between greedy in-domain evaluations
  test_episodes: 15  # episodes per evaluation
common:
  gamma: 0.99  # discount
  double_q: true  # double Q-learning targets
  grad_clip: 10.0  # global gradient-norm clip
  epsilon: [[0, 1.0], [500000, 0.05]]  # [[env_step, value], ...] piecewise-linear exploration
  target_network_update_freq: 200  # episodes between target-network copies
  replay_buffer_config: {capacity: 5000}  # replay capacity in whole episodes
  train_batch_size: 32  # episodes per update
  num_envs_per_env_runner: 8  # parallel envs (paper: "number of parallel envs")
  mixer: qmix  # monotonic hypernetwork mixer
  mixing_embed_dim: 32  # mixer embedding size
  hypernet_embed_dim: 128  # hypernetwork hidden size
  rmsprop_alpha: 0.99  # RMSprop smoothing
  rmsprop_eps: 1.0e-05  # RMSprop epsilon
mlp:
  lr: 0.0003  # RMSprop learning rate
  hidden_dim: 64  # GRU hidden size
  hypernet_activation: abs  # mixing-weight activation
  relative_features: 0  # not used by the MLP (it reads the rows as they are)
attention:
  lr: 0.0003  # RMSprop learning rate
  hidden_dim: 64  # token / GRU hidden size
  hypernet_activation: softmax  # mixing-weight activation (paper table)
  relative_features: 4  # MPEv2 rows end with pos (2) and vel (2): also given relative to the agent
