# DASP on the D4RL-style MuJoCo benchmarks (medium datasets).
# The algorithm's settings come from sb3_dasp/presets.py by name (the `preset` key: the authors' per-dataset
# settings explicit: K, radii, weights, uncertainty schedule, critics, input normalisation; the actor term's weight
# is the DASP model's own); the other
# constructor arguments take their defaults: the DASP model is the paper's with the residual forward model, at
# dasp_alpha 1 (0 on Walker2d-v5, whose preset turns the actor term off). The authors' model at their lambda of 10, on
# raw states and trained jointly from the first step, as their code trains it:
#   -params policy_kwargs:"dict(dasp_model='authors', dasp_normalize_states=False)"
# Two differences from their code remain (benchmarks/RESULTS.md, Fidelity): the initialisation is PyTorch's unless
# policy_kwargs also has weight_init='authors', and precision 'auto' trains in bf16 on AMX CPUs and GPUs with bf16,
# where they train in fp32 (-params precision:"'fp32'").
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
