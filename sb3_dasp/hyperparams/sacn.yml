# SAC-N on the D4RL-style MuJoCo benchmarks (medium datasets): 10 critics of 3 x 256, the base the RORL and DASP
# presets build on. CORL's SAC-N needs far larger ensembles on some datasets (500 critics on hopper-medium).
# Offline: n_timesteps counts gradient steps. Pick another dataset with -params dataset:"'<Minari id>'".
Hopper-v5: &mujoco
  dataset: mujoco/hopper/medium-v0
  n_timesteps: !!float 3e6
  policy: MlpPolicy
  n_critics: 10

HalfCheetah-v5:
  <<: *mujoco
  dataset: mujoco/halfcheetah/medium-v0

Walker2d-v5:
  <<: *mujoco
  dataset: mujoco/walker2d/medium-v0
