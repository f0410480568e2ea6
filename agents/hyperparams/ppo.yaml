# rl-zoo3 hyperparameters for DiLongCrowd-v0: the defaults of agents.train_config.TrainConfig,
# so `python -m rl_zoo3.train` trains what `dilong agent train` trains (the embedded plaza, cv
# forecasts). A hyperparameter file cannot set env arguments, so pass the env settings training
# runs use (agents.train_config.TRAIN_ENV_DEFAULTS) on the command line:
#   python -m rl_zoo3.train --algo ppo --env DiLongCrowd-v0 --gym-packages dilong_env \
#       -conf agents/hyperparams/ppo.yaml \
#       --env-kwargs 'config:dict(observation=dict(frame="goal"),guidance=dict(type="path"))'
# and add scene="sdd:gates/*" or predictor="dilong" to that dict for another scene or forecast.
DiLongCrowd-v0:
  n_timesteps: !!float 1e6
  policy: 'MultiInputPolicy'
  n_envs: 16
  n_steps: 128
  batch_size: 256
  n_epochs: 5
  learning_rate: !!float 3e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  normalize: "dict(norm_obs=False, norm_reward=True)"
  env_wrapper:
    - agents.curriculum.GoalCurriculum:
        start_seconds: 8.0
        steps: 600000
        n_envs: 16
  policy_kwargs: "dict(features_extractor_class=get_class_by_name('agents.features.CrowdFeaturesExtractor'),
                       features_extractor_kwargs=dict(features_dim=128, robot_dim=64, agent_dim=64,
                                                      forecast_dim=32, obstacle_dim=32, joint=True),
                       net_arch=[128, 128], log_std_init=-1.0)"
