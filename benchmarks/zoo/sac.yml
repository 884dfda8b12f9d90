# rl-zoo3's SAC `mujoco-defaults` (HalfCheetah-v4, Hopper-v4, ...), for Hopper-v5.
Hopper-v5:
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  learning_starts: 10000
