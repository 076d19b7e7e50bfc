#!/usr/bin/env bash
# CI step "install like a user": build the sdist and the wheel, install the wheel (not editable, with the zoo extra)
# into a fresh venv, and from a folder outside the checkout run .ci/wheel_smoke.py and the installed zoo launcher
# with its shipped configs, then check the files of both archives. A file missing from the wheel fails this step.
set -euo pipefail
checkout="$(cd "$(dirname "$0")/.." && pwd)"
work="$(mktemp -d "${TMPDIR:-/tmp}/sb3_epr_wheel.XXXXXX")"
trap 'rm -rf "$work"' EXIT
python3 -m venv "$work/venv"
py="$work/venv/bin/python"
"$py" -m pip install -q torch==2.13.0 build
# the sdist first, then the wheel built from it
"$py" -m build --sdist --wheel --outdir "$work/dist" "$checkout"
wheel="$(ls "$work"/dist/sb3_epr-*.whl)"
"$py" -m pip install -q "${wheel}[zoo]"
mkdir "$work/run" && cd "$work/run"
export SB3_EPR_CHECKOUT="$checkout" OMP_NUM_THREADS=1
"$py" "$checkout/.ci/wheel_smoke.py"
# the launcher's default config (shipped epr.yml), then a shipped config named by its short name
"$py" -m sb3_epr.zoo train --algo epr --env Pendulum-v1 -n 200 --num-threads 1 --log-folder logs
"$py" -m sb3_epr.zoo train --algo epr --env PendulumNoVel-v1 -n 200 --num-threads 1 --log-folder logs --conf-file epr_paper
ls logs/epr/Pendulum-v1_1/Pendulum-v1.zip logs/epr/PendulumNoVel-v1_1/PendulumNoVel-v1.zip
"$py" - "$work/dist" <<'PY'
import pathlib, sys, tarfile, zipfile

import yaml

config = dict(yaml.unsafe_load(open("logs/epr/PendulumNoVel-v1_1/PendulumNoVel-v1/config.yml")))
assert config["history_length"] == 4 and config["batch_size"] == 256, config  # epr_paper.yml's entry
dist = pathlib.Path(sys.argv[1])
wheel = zipfile.ZipFile(next(dist.glob("sb3_epr-*.whl"))).namelist()
sdist = tarfile.open(next(dist.glob("sb3_epr-*.tar.gz"))).getnames()
shipped = ["common/__init__.py", "epr/__init__.py", "wrappers/__init__.py", "py.typed", "version.txt"]
shipped += ["zoo_configs/epr.yml", "zoo_configs/epr_paper.yml", "zoo_configs/benchmark/sac.yml"]
for name in shipped:
    assert f"sb3_epr/{name}" in wheel, f"sb3_epr/{name} is missing from the wheel"
for name in ("zoo_configs/epr.yml", "LICENSE", "CHANGELOG.md", "setup.py", "MANIFEST.in"):
    assert any(n.endswith("/" + name) for n in sdist), f"{name} is missing from the sdist"
print(f"wheel: {len(wheel)} files, sdist: {len(sdist)} files")
PY
echo "wheel smoke: OK"
