# EDAC on the D4RL-style MuJoCo benchmarks (medium datasets): SAC-N with the gradient-diversity term eta = 1
# (CORL's EDAC uses eta 1 with 10-50 critics per dataset; here 10, as the RORL and DASP presets).
# Offline: n_timesteps counts gradient steps. Pick another dataset with -params dataset:"'<Minari id>'".
Hopper-v5: &mujoco
  dataset: mujoco/hopper/medium-v0
  n_timesteps: !!float 3e6
  policy: MlpPolicy
  n_critics: 10
  eta: 1.0

HalfCheetah-v5:
  <<: *mujoco
  dataset: mujoco/halfcheetah/medium-v0

Walker2d-v5:
  <<: *mujoco
  dataset: mujoco/walker2d/medium-v0
