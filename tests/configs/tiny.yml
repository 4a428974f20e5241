# A tiny RecurrentPPO config for the CLI and resume tests (seconds, not minutes).
ObjectNav-IOM-v0:
  policy: iomnav_sb3.policies.IOMLstmPolicy
  n_envs: 1
  n_timesteps: 256
  n_steps: 64
  batch_size: 64
  n_epochs: 1
  learning_rate: lin_3e-4
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  policy_kwargs: "dict(lstm_hidden_size=32)"
  env_kwargs:
    scenes: [FloorPlan401, FloorPlan402]
