# Ablation row "iom_rm": obstacle_memory=iom, target_aggregation=mean, reward=iom.
#   python -m rl_zoo3.train --algo ppo_lstm --env ObjectNav-IOM-v0 --gym-packages iomnav_sb3 \
#     --conf-file zoo_configs/ablations/iom_rm.yml --num-threads 1
ObjectNav-IOM-v0: &row
  policy: iomnav_sb3.policies.IOMLstmPolicy
  callback: iomnav_sb3.policies.FastSequenceBuffer
  policy_kwargs: "dict(features_extractor_kwargs=dict(obstacle_memory='iom', target_aggregation='mean'))"
  env_kwargs:
    reward: iom
  monitor_kwargs: dict(info_keywords=('is_success',))
  n_timesteps: !!float 5e6
  n_envs: 8
  n_steps: 128
  batch_size: 256
  n_epochs: 4
  learning_rate: !!float 1e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
  vf_coef: 0.5
  max_grad_norm: 0.5

ObjectNav-IOM-RoboTHOR-v0: *row  # the same row on the RoboTHOR-like apartments
