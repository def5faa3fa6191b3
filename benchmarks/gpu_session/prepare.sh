#!/usr/bin/env bash
# Run HERE (the CPU machine), in the repository root, before the one device call of a GPU session.
# Fetches what the bare GPU machine lacks into two git-ignored folders that the call carries:
#   .whl/  Python 3.12 wheels of scflow's dependencies missing from the GPU image (moderngl, glcontext, trimesh)
#   .gl/   the GL/EGL loader packages (NVIDIA's EGL driver is there; the loaders are not)
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
grep -qx '/.gl/' .git/info/exclude 2>/dev/null || echo '/.gl/' >> .git/info/exclude
PY=${PY:-.venv/bin/python}
mkdir -p .whl .gl
"$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  --platform manylinux1_x86_64 -d .whl moderngl==5.13.0 glcontext==3.1.0 trimesh==5.2.5
if [ -z "$(ls .gl/*.deb 2>/dev/null)" ]; then
  o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
  mkdir -p /tmp/amd64/partial
  apt-get $o update -qq
  (cd .gl && apt-get $o download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
fi
du -sh .whl .gl
echo "ready: call the device with carry [\".whl\", \".gl\"] and command 'bash benchmarks/gpu_session/run.sh'"
