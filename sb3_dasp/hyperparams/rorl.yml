# RORL on the D4RL-style MuJoCo benchmarks (medium datasets).
# The algorithm's settings come from sb3_dasp/presets.py by name (the `preset` key: the authors' per-dataset
# settings explicit: K, radii, weights, uncertainty schedule, critics, input normalisation); the other constructor
# arguments take their defaults (the authors' values).
# Pick another dataset's settings with:
#   -params preset:"'hopper-medium-replay'" dataset:"'local/hopper/medium-replay-v0'"
# Offline: n_timesteps counts gradient steps (3000 epochs x 1000 in the authors' runs).
Hopper-v5:
  preset: hopper-medium
  dataset: mujoco/hopper/medium-v0
  n_timesteps: !!float 3e6
  policy: MlpPolicy

HalfCheetah-v5:
  preset: halfcheetah-medium
  dataset: mujoco/halfcheetah/medium-v0
  n_timesteps: !!float 3e6
  policy: MlpPolicy

Walker2d-v5:
  preset: walker2d-medium
  dataset: mujoco/walker2d/medium-v0
  n_timesteps: !!float 3e6
  policy: MlpPolicy
