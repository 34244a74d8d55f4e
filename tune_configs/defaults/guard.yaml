# QMIX defaults for MPEv2 guard: the reference code's configs (the paper's appendix agrees).
# Keys are QMIXConfig attribute names. `common` holds both backbones' values, `mlp` / `attention`
# the per-backbone ones, and one section per method (qmix_mlp, ff_mlp, qmix_attention, ff_attention, refil, ff_refil;
# the *_noda methods use their FlickerFusion method's section) the per-(env, method) values:
# exploration, learning rate and the two agent widths. tests/test_configs.py checks every key, that
# `common` equals QMIXConfig's code defaults except num_envs_per_env_runner, and the method table.
budget:
  total_env_steps: 3000000  # training budget per run (paper: 3M env steps)
  test_interval: 20000  # env steps between greedy in-domain evaluations
  test_episodes: 15  # episodes per evaluation
common:
  gamma: 0.99  # discount
  double_q: true  # double Q-learning targets
  grad_clip: 10.0  # global gradient-norm clip
  target_network_update_freq: 200  # episodes between target-network copies
  replay_buffer_config: {capacity: 5000}  # replay capacity in whole episodes
  train_batch_size: 32  # episodes per update
  num_updates_per_iteration: 8  # gradient updates per sampled batch of parallel episodes (reference: training_iters)
  reward_standardization: true  # z-score the batch's rewards before the TD target (reference: on)
  bootstrap_truncation: false  # the time limit is terminal: no bootstrap on the last step (reference: so)
  num_envs_per_env_runner: 8  # parallel envs (reference: batch_size_run)
  attn_embed_dim: 128  # attention token width, agent network (reference: attn_embed_dim; the MLP ignores it)
  n_heads: 4  # attention heads of the agent and of the flex_qmix hypernetworks (reference: attn_n_heads)
  mixing_embed_dim: 32  # mixer embedding size
  hypernet_embed_dim: 128  # hypernetwork hidden size
  mixer_entities: agents  # rows flex_qmix attends: the agents' only, as the reference (its entity_mask marks only agents present); unused by qmix
  rmsprop_alpha: 0.99  # RMSprop smoothing
  rmsprop_eps: 1.0e-05  # RMSprop epsilon
mlp:
  mixer: qmix  # monotonic mixer, MLP hypernetworks over the flat state (the reference's qmix.yaml)
  hypernet_activation: abs  # mixing-weight activation
  absent_agents: reference  # every agent slot runs from zero observations while absent and is mixed (the reference's QMIX-MLP; chosen by the A/B of results/reference/README.md)
attention:
  mixer: flex_qmix  # monotonic mixer, attention hypernetworks over the entity rows with last actions (reference: flex_qmix)
  hypernet_activation: softmax  # mixing-weight activation: softmax over the embedding (reference: softmax_mixing_weights)
  absent_agents: masked  # absent agents contribute nothing (the reference's attention agent zeroes their Q and its mixer masks them)
qmix_mlp:
  epsilon: [[0, 1.0], [500000, 0.05]]  # [[env_step, value], ...] linear from 1.0 to 0.05 over 500000 steps
  lr: 0.0003  # RMSprop learning rate
  rnn_input_dim: 64  # width of the fc layer in front of the GRU (MLP input -> fc)
  rnn_hidden_dim: 256  # GRU state width
ff_mlp:
  epsilon: [[0, 1.0], [500000, 0.05]]  # [[env_step, value], ...] linear from 1.0 to 0.05 over 500000 steps
  lr: 0.0003  # RMSprop learning rate
  rnn_input_dim: 64  # width of the fc layer in front of the GRU (MLP input -> fc)
  rnn_hidden_dim: 256  # GRU state width
qmix_attention:
  epsilon: [[0, 1.0], [500000, 0.05]]  # [[env_step, value], ...] linear from 1.0 to 0.05 over 500000 steps
  lr: 0.0003  # RMSprop learning rate
  rnn_input_dim: 32  # width of the fc layer in front of the GRU (attention output -> fc)
  rnn_hidden_dim: 64  # GRU state width
ff_attention:
  epsilon: [[0, 1.0], [5000000, 0.05]]  # [[env_step, value], ...] linear from 1.0 to 0.05 over 5000000 steps (anneals past the 3M budget, as the reference ran)
  lr: 0.0003  # RMSprop learning rate
  rnn_input_dim: 32  # width of the fc layer in front of the GRU (attention output -> fc)
  rnn_hidden_dim: 64  # GRU state width
refil:  # REFIL (the reference's refil config; mixer, replay, batch and updates as qmix_attention)
  epsilon: [[0, 1.0], [500000, 0.05]]  # [[env_step, value], ...] linear from 1.0 to 0.05 over 500000 steps
  lr: 0.0003  # RMSprop learning rate
  rnn_input_dim: 64  # width of the fc layer in front of the GRU (attention output -> fc; the reference's default)
  rnn_hidden_dim: 64  # GRU state width
ff_refil:  # FlickerFusion + REFIL: refil's lr and widths, ff_attention's exploration (no reference config)
  epsilon: [[0, 1.0], [5000000, 0.05]]  # [[env_step, value], ...] linear from 1.0 to 0.05 over 5000000 steps (anneals past the 3M budget, as the reference ran)
  lr: 0.0003  # RMSprop learning rate
  rnn_input_dim: 64  # width of the fc layer in front of the GRU (attention output -> fc; the reference's default)
  rnn_hidden_dim: 64  # GRU state width
