#!/usr/bin/env bash
# Here, before a device check: download into .whl/ (ignored by git, carried to the device machine) the wheels that
# the device image lacks for the benchmarks (Python 3.12, x86-64; its torch, numpy and h5py are used as they are).
set -euo pipefail
cd "$(dirname "$0")/.."
grep -qx "/.whl/" .git/info/exclude 2>/dev/null || echo "/.whl/" >> .git/info/exclude
python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl \
  stable-baselines3==2.9.2 gymnasium==1.4.0 farama-notifications==0.0.6 minari==0.5.4 mujoco==4.1.0 \
  mujoco-core==4.1.0 mujoco-studio==4.1.0 glfw==2.11.1 pyopengl==4.0.0
du -sh .whl
