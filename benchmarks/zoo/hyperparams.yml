# rl-zoo3 hyperparameters for the external-policy measurements (docs/guide/trained-elsewhere.md).
# rl-zoo3 2.9 lists its MuJoCo defaults under the -v4 ids only; these are the same entries for -v5.
# PPO: rl-zoo3's `mujoco-defaults` for PPO (Ant-v4): VecNormalize on, SB3's PPO defaults otherwise.
Humanoid-v5:
  normalize: true
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
