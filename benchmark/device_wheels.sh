#!/usr/bin/env bash
# For a GPU machine without network: download, on a machine with network, what benchmark/device_check.sh (and the
# scripts) need there, beside the PyTorch that machine already has:
#   .whl/  Linux x86-64 wheels, for the offline machine's CPython (--python-version), of mujoco==3.3.0
#          metaworld==3.1.1 gymnasium==1.4.0 open_clip_torch==4.3.0 tyro==1.0.17 tensorboard==2.22.0 and of their
#          dependencies, at the versions of this checkout's .venv; never torch's own family (torch, torchvision,
#          triton, the CUDA libraries: the offline machine's build is used), nor a package the offline machine
#          already has (--have: its `pip freeze`, copied here)
#   .gl/   the GL loader libraries as Debian .deb files (libEGL and friends: MuJoCo renders through EGL)
# Then copy the checkout with both folders to that machine and run `bash benchmark/device_check.sh` there: where it
# finds no .venv it installs the wheels (pip --target, PYTHONPATH) and, as root, unpacks the .deb files. Neither
# folder is committed (.gitignore: /.whl/ and /.gl/).
#
# usage: bash benchmark/device_wheels.sh [--python-version X.Y] [--have FREEZE.txt] [--dest DIR] [--gl-dest DIR]
#        [--no-gl]   (defaults: this .venv's Python version, nothing had, .whl, .gl)
set -euo pipefail

REPO_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO_ROOT"
DEST=.whl
GL_DEST=.gl
GL=1
PYTHON="${PYTHON:-.venv/bin/python}"
PY_VERSION=""
HAVE=""
while (($#)); do
    case "$1" in
        --dest) DEST="$2"; shift ;;
        --gl-dest) GL_DEST="$2"; shift ;;
        --python-version) PY_VERSION="$2"; shift ;;
        --have) HAVE="$2"; shift ;;
        --no-gl) GL=0 ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
        *) echo "error: unknown option $1" >&2; exit 2 ;;
    esac
    shift
done

[[ -n "$PY_VERSION" ]] || PY_VERSION="$("$PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
PINNED="mujoco==3.3.0 metaworld==3.1.1 gymnasium==1.4.0 open_clip_torch==4.3.0 tyro==1.0.17 tensorboard==2.22.0"
[[ "$PY_VERSION" =~ ^3\.[0-9]+$ ]] || { echo "error: --python-version must be 3.X, not $PY_VERSION" >&2; exit 2; }
[[ -z "$HAVE" || -f "$HAVE" ]] || { echo "error: --have $HAVE: no such file (the offline machine's pip freeze)" >&2; exit 2; }
# the offline machine's packages (name==version lines of its pip freeze), and torch's family: not downloaded
HAD="torch torchvision torchaudio triton $( [[ -z "$HAVE" ]] || sed -n 's/^\([A-Za-z0-9_.-]*\) *[=@].*/\1/p' "$HAVE")"

# name==version of the pinned packages and of their dependencies (markers read for that CPython on Linux),
# from the metadata of the packages installed in this checkout's .venv.
requirements() {
    "$PYTHON" - "$PINNED" "$HAD" "$PY_VERSION" <<'EOF'
import importlib.metadata as md
import re
import sys

from packaging.markers import default_environment
from packaging.requirements import Requirement

pinned, had = (s.split() for s in sys.argv[1:3])
python = sys.argv[3]
norm = lambda name: re.sub(r"[-_.]+", "-", name).lower()
pins = {norm(name): version for name, version in (p.split("==") for p in pinned)}
skip = {norm(n) for n in had} - set(pins)
env = {**default_environment(), "python_version": python, "python_full_version": f"{python}.0", "extra": ""}
wanted, todo = {}, list(pins)
while todo:
    name = norm(todo.pop())
    if name in wanted or name in skip or name.startswith(("nvidia-", "cuda-")):
        continue
    wanted[name] = pins.get(name) or md.version(name)
    for dep in map(Requirement, md.requires(name) or []):
        if dep.marker is None or dep.marker.evaluate(env):
            todo.append(dep.name)
print("\n".join(f"{n}=={v}" for n, v in sorted(wanted.items())))
EOF
}

mkdir -p "$DEST"
rm -f "$DEST"/*.whl  # one version of each: two stop the install there
BASE=(--platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64
    --platform manylinux2014_x86_64 --platform manylinux1_x86_64)
MORE=()
for n in 24 31 34 35 39; do MORE+=(--platform "manylinux_2_${n}_x86_64"); done
for req in $(requirements); do
    echo "--- $req"
    download=("$PYTHON" -m pip download -q --no-deps --only-binary=:all: --python-version "$PY_VERSION" --implementation cp
        "${BASE[@]}" -d "$DEST" "$req")
    "${download[@]}" || "${download[@]}" "${MORE[@]}"
done

if ((GL)); then
    echo "--- GL loaders (Debian packages, amd64)"
    mkdir -p "$GL_DEST" /tmp/amd64/partial
    rm -f "$GL_DEST"/*.deb
    o=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64)
    apt-get "${o[@]}" update -qq
    (cd "$GL_DEST" && apt-get "${o[@]}" download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
fi

echo
ls -l "$DEST"
du -sh "$DEST"
if ((GL)); then ls -l "$GL_DEST"; du -sh "$GL_DEST"; fi
echo "copy the checkout with $DEST and $GL_DEST to the offline machine, then run bash benchmark/device_check.sh there"
