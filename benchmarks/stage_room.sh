#!/usr/bin/env bash
# A copy of the Cube Diorama room small enough to travel to the GPU machine
# beside the working tree (the whole room is 39 MB; a call carries 64 MiB and
# the tree with the shipped priors is about 32 MB): every STRIDE-th frame
# (default 3, i.e. 34 of 100 frames, about 13 MB) with its colour, depth and
# instance images, into the git-ignored .room/room. Then carry [".room"] and
# start the command with `cp -r .room/room /tmp/room;`.
#   STRIDE=3 bash benchmarks/stage_room.sh [ROOM]
set -euo pipefail
root="$(git rev-parse --show-toplevel)"; cd "$root"
src="${1:-../shared/datasets/cube_diorama/room}"
stride="${STRIDE:-3}"
grep -qxF '/.room/' .git/info/exclude 2>/dev/null || echo '/.room/' >> .git/info/exclude
rm -rf .room && mkdir -p .room/room/images
python3 - "$src" .room/room "$stride" <<'PY'
import json, pathlib, shutil, sys

src, dst, stride = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), int(sys.argv[3])
doc = json.loads((src / "transforms.json").read_text())
frames = doc["frames"][::stride]
for frame in frames:
    for key in ("file_path", "depth_path"):
        path = frame[key] if frame[key].endswith(".png") else frame[key] + ".png"
        shutil.copy2(src / path, dst / path)
    stem = frame["file_path"].removesuffix(".png")
    shutil.copy2(src / f"{stem}.instance.png", dst / f"{stem}.instance.png")
doc["frames"] = frames
(dst / "transforms.json").write_text(json.dumps(doc, indent=1))
print(f"{len(frames)} of {len(json.loads((src / 'transforms.json').read_text())['frames'])} frames -> {dst}")
PY
du -sh .room/room
