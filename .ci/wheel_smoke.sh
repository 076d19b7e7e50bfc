#!/usr/bin/env bash
# CI step "install like a user": build the sdist and the wheel, install the wheel (not editable, with the zoo extra)
# into a fresh venv, and from a folder outside the checkout run .ci/wheel_smoke.py and the installed zoo launcher
# with its shipped default config. A file missing from the wheel fails this step.
set -euo pipefail
checkout="$(cd "$(dirname "$0")/.." && pwd)"
work="$(mktemp -d "${TMPDIR:-/tmp}/sb3_epr_wheel.XXXXXX")"
trap 'rm -rf "$work"' EXIT
python3 -m venv "$work/venv"
py="$work/venv/bin/python"
"$py" -m pip install -q torch==2.13.0 build
"$py" -m build --sdist --wheel --outdir "$work/dist" "$checkout"
# the wheel is built from the sdist: both must hold the package
"$py" - "$work/dist" <<'PY'
import pathlib, sys, tarfile, zipfile
dist = pathlib.Path(sys.argv[1])
wheel = zipfile.ZipFile(next(dist.glob("sb3_epr-*.whl"))).namelist()
sdist = tarfile.open(next(dist.glob("sb3_epr-*.tar.gz"))).getnames()
for name in ("sb3_epr/common/__init__.py", "sb3_epr/py.typed", "sb3_epr/zoo_configs/epr.yml"):
    assert name in wheel, f"{name} is missing from the wheel"
for name in ("zoo_configs/epr.yml", "LICENSE", "CHANGELOG.md"):
    assert any(n.endswith("/" + name) for n in sdist), f"{name} is missing from the sdist"
print(f"wheel: {len(wheel)} files, sdist: {len(sdist)} files")
PY
wheel="$(ls "$work"/dist/sb3_epr-*.whl)"
"$py" -m pip install -q "${wheel}[zoo]"
mkdir "$work/run" && cd "$work/run"
export SB3_EPR_CHECKOUT="$checkout" OMP_NUM_THREADS=1
"$py" "$checkout/.ci/wheel_smoke.py"
"$py" -m sb3_epr.zoo train --algo epr --env Pendulum-v1 -n 200 --num-threads 1 --log-folder logs
"$py" -m sb3_epr.zoo train --algo epr --env PendulumNoVel-v1 -n 200 --num-threads 1 --log-folder logs --conf-file epr_paper
ls logs/epr/Pendulum-v1_1/Pendulum-v1.zip logs/epr/PendulumNoVel-v1_1/PendulumNoVel-v1.zip
"$py" -c "import yaml, sys; c = dict(yaml.unsafe_load(open(sys.argv[1]))); assert c[\"history_length\"] == 4 and c[\"batch_size\"] == 256, c" logs/epr/PendulumNoVel-v1_1/PendulumNoVel-v1/config.yml
echo "wheel smoke: OK"
