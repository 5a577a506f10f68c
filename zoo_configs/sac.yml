# Behaviour-data collection: SAC from Stable-Baselines3, trained on one training task at a time;
# every transition it experiences becomes that task's offline dataset (the paper's replay-buffer datasets).
# rl-zoo format, keyed by env id. n_timesteps is the number of transitions per task (paper: 200,000; 40,000
# for Pendulum-gravity). The other values are rl-zoo's SAC settings for the MuJoCo envs, with learning_starts
# scaled to the shorter budget; the first learning_starts transitions are uniformly random actions, which gives
# the datasets the paper's random-to-good mix of policies.
DoraCheetahGravity-v0: &mujoco
  n_timesteps: !!float 2e5
  policy: 'MlpPolicy'
  learning_starts: 10000
  learning_rate: !!float 3e-4
  buffer_size: 200000
  batch_size: 256
  tau: 0.005
  gamma: 0.99
  train_freq: 1
  gradient_steps: 1
  ent_coef: 'auto'
  policy_kwargs:
    net_arch: [256, 256]

DoraCheetahDof-v0:
  <<: *mujoco

DoraCheetahTorso-v0:
  <<: *mujoco

DoraHopperGravity-v0:
  <<: *mujoco

DoraWalkerGravity-v0:
  <<: *mujoco

DoraPendulumGravity-v0:
  <<: *mujoco
  n_timesteps: !!float 4e4
  learning_starts: 5000
  buffer_size: 40000

# Not one of the paper's settings (nonstationary_envs' actuator family): Pendulum-gravity's budget.
DoraPendulumActuator-v0:
  <<: *mujoco
  n_timesteps: !!float 4e4
  learning_starts: 5000
  buffer_size: 40000
