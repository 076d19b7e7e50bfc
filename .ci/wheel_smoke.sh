#!/usr/bin/env bash
# CI step "install like a user": build the sdist and the wheel, install the wheel (not editable, with the zoo extra)
# into a fresh venv, and from a folder outside the checkout run .ci/wheel_smoke.py and the installed zoo launcher
# with its shipped configs (train, --help, enjoy, record_video, push_to_hub to a local Hub cache, load_from_hub from
# it offline, enjoy), then check the files of both archives and the video. A file missing from the wheel, or a
# package missing from the zoo extra, fails this step.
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
export SB3_EPR_CHECKOUT="$checkout" OMP_NUM_THREADS=1 MUJOCO_GL="${MUJOCO_GL:-egl}"
"$py" "$checkout/.ci/wheel_smoke.py"
# the launcher's default config (shipped epr.yml), then a shipped config named by its short name
"$py" -m sb3_epr.zoo train --algo epr --env Pendulum-v1 -n 200 --num-threads 1 --log-folder logs
"$py" -m sb3_epr.zoo train --algo epr --env PendulumNoVel-v1 -n 200 --num-threads 1 --log-folder logs --conf-file epr_paper
ls logs/epr/Pendulum-v1_1/Pendulum-v1.zip logs/epr/PendulumNoVel-v1_1/PendulumNoVel-v1.zip
# what comes after train, from the wheel: the launcher's help, enjoy, a video, the Hub folder, a download of it from
# the local Hugging Face cache with no network, and enjoy again on the download
"$py" -m sb3_epr.zoo --help > help.txt && grep -q record_video help.txt
"$py" -m sb3_epr.zoo enjoy --algo epr --env PendulumNoVel-v1 -f logs -n 201 --no-render | tee enjoy.txt
grep -q "Episode Length 200" enjoy.txt
"$py" -m sb3_epr.zoo record_video --algo epr --env PendulumNoVel-v1 -f logs -n 50 -o videos
"$py" -m sb3_epr.zoo push_to_hub --algo epr --env PendulumNoVel-v1 -f logs -orga smoke -n 20 --n-eval-episodes 1 \
    --no-upload --local-cache "$work/hf_cache"
HF_HUB_OFFLINE=1 HF_HUB_CACHE="$work/hf_cache" TRUST_REMOTE_CODE=True \
    "$py" -m sb3_epr.zoo load_from_hub --algo epr --env PendulumNoVel-v1 -orga smoke -f downloaded
"$py" -m sb3_epr.zoo enjoy --algo epr --env PendulumNoVel-v1 -f downloaded -n 201 --no-render > enjoy_downloaded.txt
grep -q "Episode Length 200" enjoy_downloaded.txt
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
# the video: an MP4 of 50 steps (the reset's frame and one a step), 500x500 frames
import imageio.v2 as imageio

(video,) = pathlib.Path("videos").glob("final-model-epr-PendulumNoVel-v1-*.mp4")
with imageio.get_reader(video) as reader:
    frames = [frame for frame in reader]
assert 50 <= len(frames) <= 51 and frames[0].shape == (500, 500, 3), (len(frames), frames[0].shape)
card = pathlib.Path("hub/epr-PendulumNoVel-v1/README.md").read_text()
assert "# **EPR** Agent playing **PendulumNoVel-v1**" in card and "History window: L = 4" in card, card[:2000]
print(f"record_video: {video.name}, {len(frames)} frames; push_to_hub: the model card names EPR")
PY
echo "wheel smoke: OK"
