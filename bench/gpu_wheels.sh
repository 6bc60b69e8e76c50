#!/usr/bin/env bash
# The wheels bench/gpu_suite.sh needs on a GPU machine that has numpy, scipy and PyTorch but not the project's other
# packages and no registry (the device tool's machine: ../shared/tools/DEVICE.md). Run here, from the repository
# root: bash bench/gpu_wheels.sh. Three git-ignored folders, carried separately because of the 64 MiB carry limit:
#   .whl/         3.9 MB  the project's pure-Python needs (trimesh, meshio, rich, tyro and theirs), pytest, scikit-fem's
#                         needs for the tests, Ray's small needs (jsonschema, msgpack, click): every step but newton and app
#   .whl_newton/  4.5 MB  newton 1.8.0 (the peer benchmark, on warp-lang 1.19.0) and scikit-fem (the P1 FEM reference)
#   .whl_app/     6.2 MB  viser and what it imports that a PyTorch machine may lack: the app step
#   .whl_ray/a, .whl_ray/b  14 MB each  Ray 2.61.0 without its Java jars, dashboard UI and libraries (rllib, data,
#                         serve, train, tune, ...): what `tissue-mppi sweep --ray` needs, as an xz tar in two halves
#                         (81 MB as a wheel: over one call's carry beside the Warp kit)
# Wheels already there are kept. newton's tests and example assets, zstandard's cffi backend and viser's client
# sources are stripped (not used there; the built client stays).
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
download() {  # download FOLDER NAME==VERSION...
  local dir=$1; shift
  mkdir -p "$dir"
  for w in "$@"; do
    (ls "$dir" 2>/dev/null || true) | grep -qi "^${w%%==*}-${w##*==}-\|^$(tr '-' '_' <<<"${w%%==*}")-${w##*==}-" && continue
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
      --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d "$dir" "$w"
  done
}
strip() {  # strip WHEEL PATTERN...: remove the members matching each pattern from WHEEL
  local w=$1; shift
  local tmp
  tmp=$(mktemp -d)
  python3 -m zipfile -e "$w" "$tmp/x"
  for p in "$@"; do rm -rf "$tmp"/x/$p; done
  (cd "$tmp/x" && python3 -m zipfile -c "$tmp/$(basename "$w")" ./*) && mv "$tmp/$(basename "$w")" "$w"
  rm -rf "$tmp"
}
download .whl trimesh==5.2.5 meshio==5.3.5 rich==14.3.4 markdown-it-py==4.3.0 mdurl==0.1.2 pygments==2.20.0 \
  pytest==9.0.3 pluggy==1.6.0 iniconfig==2.3.0 packaging==26.2 tyro==1.0.17 docstring-parser==0.18.0 \
  typeguard==4.7.0 typing-extensions==4.15.0
# what Ray imports that a PyTorch machine may lack (0.6 MB; carried in .whl, Ray itself in .whl_ray)
download .whl jsonschema==4.26.0 referencing==0.37.0 rpds-py==0.30.0 attrs==26.1.0 jsonschema-specifications==2025.9.1 \
  msgpack==1.2.4 click==8.4.0
download .whl_newton newton==1.8.0 scikit-fem==12.0.2
download .whl_app viser==1.1.1 msgspec==0.23.0 zstandard==0.26.0 websockets==16.1.1 imageio==2.38.2 tqdm==4.70.1
for w in .whl_newton/newton-*.whl; do
  python3 -m zipfile -l "$w" | grep -q "newton/tests/" && strip "$w" newton/tests newton/examples/assets
done
for w in .whl_app/zstandard-*.whl .whl_app/viser-*.whl; do
  python3 -m zipfile -l "$w" | grep -qE "zstandard/_cffi|viser/client/src/" && strip "$w" "zstandard/_cffi*.so" viser/client/src
done
du -sh .whl .whl_newton .whl_app

# Ray, stripped to what sweeps use, as a tar (file modes kept: its gcs_server and raylet are executables), in halves
if [[ ! -f .whl_ray/b/ray.tar.xz.part.ab ]]; then
  tmp=$(mktemp -d)
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux2014_x86_64 -d "$tmp" ray==2.61.0
  python3 - "$tmp"/ray-*.whl "$tmp/x" <<'PY'
import os, sys, zipfile
z = zipfile.ZipFile(sys.argv[1])
for i in z.infolist():
    path = z.extract(i, sys.argv[2])
    if (i.external_attr >> 16) & 0o777:
        os.chmod(path, (i.external_attr >> 16) & 0o777)
PY
  (cd "$tmp/x" && rm -rf ray/jars ray/dashboard/client/build ray/rllib ray/data ray/serve ray/llm ray/train ray/tune \
    ray/air ray/workflow && tar -cf - ray ray-*.dist-info | xz -T2 -6 > "$tmp/ray.tar.xz")
  mkdir -p .whl_ray/a .whl_ray/b
  split -n 2 "$tmp/ray.tar.xz" "$tmp/ray.tar.xz.part."
  mv "$tmp/ray.tar.xz.part.aa" .whl_ray/a/ && mv "$tmp/ray.tar.xz.part.ab" .whl_ray/b/
  rm -rf "$tmp"
fi
