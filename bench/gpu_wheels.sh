#!/usr/bin/env bash
# The wheels bench/gpu_session.sh needs on the GPU machine (no registry there; it has numpy, scipy, PyTorch):
# newton (the peer benchmark; pure Python, on the kit's warp-lang 1.19.0), the project's pure-Python needs
# (trimesh, meshio, rich + its needs), scikit-fem (the P1 FEM static reference), pytest (+ its needs) and tyro
# (+ its needs) for the CUDA experiment. Into .whl/ (git-ignored), 3.3 MB, and newton with scikit-fem into .whl_newton/
# (4.5 MB; only bench_newton and the FEM reference need them): gpu_main.sh carries ".whl" (with the kit and .whl_app
# the 64 MiB carry was exceeded in session 9 with them in .whl), gpu_session.sh ".whl" and ".whl_newton".
# Usage (from the repository root): bash bench/gpu_wheels.sh
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
mkdir -p .whl
WHEELS=(newton==1.8.0 trimesh==5.2.5 meshio==5.3.5 rich==14.3.4 markdown-it-py==4.3.0 mdurl==0.1.2 pygments==2.20.0
        scikit-fem==12.0.2 pytest==9.0.3 pluggy==1.6.0 iniconfig==2.3.0 packaging==26.2 tyro==1.0.17
        docstring-parser==0.18.0 typeguard==4.7.0 typing-extensions==4.15.0)
for w in "${WHEELS[@]}"; do
  name=${w%%==*}
  (ls .whl/ .whl_newton/ 2>/dev/null || true) | grep -i "^${name//-/_}-${w##*==}-" >/dev/null && continue
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    -d .whl "$w"
done
# newton's own tests and example assets are not needed there: 8.6 -> 4.5 MB (the carry limit is 64 MiB with the kit)
w=$( (ls .whl/newton-*.whl .whl_newton/newton-*.whl 2>/dev/null || true) | head -n 1)
if python3 -m zipfile -l "$w" | grep -c "newton/tests/" >/dev/null; then
  tmp=$(mktemp -d)
  python3 -m zipfile -e "$w" "$tmp/x" && rm -rf "$tmp/x/newton/tests" "$tmp/x/newton/examples/assets"
  (cd "$tmp/x" && python3 -m zipfile -c "$tmp/$(basename "$w")" newton newton-*.dist-info) && mv "$tmp/$(basename "$w")" "$w"
  rm -rf "$tmp"
fi
mkdir -p .whl_newton
mv .whl/newton-*.whl .whl/scikit_fem-*.whl .whl_newton/ 2>/dev/null || true
ls .whl .whl_newton && du -sh .whl .whl_newton
