#!/usr/bin/env bash
# Ray for a GPU machine that reaches no registry (the device tool's: ../shared/tools/DEVICE.md), for
# `tissue-mppi sweep --ray`, bench/bench_sweep.py and bench/sweep_scaling.py there. Run here, from the repository root:
#   bash bench/ray_wheels.sh            # writes .whl_ray/ (git-ignored; about 45 MB)
# The Ray wheel (about 78 MB) is larger than one device call may carry (64 MiB); its parts a sweep never imports
# are stripped (ray/jars: Java workers, 32 MB; rllib, serve, data, llm, tune, train), which leaves it and the pure-Python
# or small packages it needs that a PyTorch machine may lack in one folder. On the GPU machine (after the warp kit's
# two calls, on the warm machine):
#   carry [".whl_ray"], command `bash .whl_ray/install.sh && export PYTHONPATH=/tmp/site && ...`
# RAY_VERSION (default: the Ray installed here) and PY (3.12) select the wheels.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
grep -qx '/.whl_ray/' .git/info/exclude 2>/dev/null || echo '/.whl_ray/' >> .git/info/exclude
ver=${RAY_VERSION:-$(python3 -c 'import ray; print(ray.__version__)' 2>/dev/null || echo 2.61.0)}
py=${PY:-3.12}
dir=.whl_ray
mkdir -p "$dir"
download() {  # download NAME==VERSION or NAME: the manylinux / pure-Python wheel for Python $py
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version "$py" --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d "$dir" "$@"
}
if ! ls "$dir"/ray-"$ver"-*.whl >/dev/null 2>&1; then
  download "ray==$ver"
  # copy the wheel's members but the stripped folders, keeping each member's mode (the raylet and GCS binaries must
  # stay executable)
  python3 - "$(ls "$dir"/ray-"$ver"-*.whl)" <<'EOP'
import shutil, sys, zipfile
path = sys.argv[1]
drop = tuple(f"ray/{d}/" for d in ("jars", "rllib", "serve", "data", "llm", "tune", "train"))
with zipfile.ZipFile(path) as src, zipfile.ZipFile(path + ".tmp", "w", zipfile.ZIP_DEFLATED) as dst:
    for info in src.infolist():
        if not info.filename.startswith(drop):
            dst.writestr(info, src.read(info))
shutil.move(path + ".tmp", path)
EOP
fi
for pkg in msgpack click jsonschema jsonschema-specifications referencing rpds-py attrs protobuf pyyaml filelock \
           packaging requests urllib3 idna certifi charset-normalizer typing-extensions; do
  ls "$dir" | grep -qi "^$(tr '-' '_' <<<"$pkg")-\|^$pkg-" || download "$pkg"
done
cat > "$dir/install.sh" <<'EOS'
# on the GPU machine: Ray and its needs into /tmp/site (beside the warp kit's), then a check that it imports
set -e
_d=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "$_d"/*.whl
PYTHONPATH=/tmp/site${PYTHONPATH:+:$PYTHONPATH} python3 -c "import ray; print('ray', ray.__version__)"
EOS
du -sh "$dir"
