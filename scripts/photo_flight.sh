#!/usr/bin/env bash
# A flight with photographs on the hallway walls, through a bag on disk, and its
# replay: the photo-texture check of the front end and the pipeline.
#
# The photographs are the sample images that ship inside the scikit-image wheel
# (brick, gravel, grass: real surface textures; coffee, astronaut, motorcycle:
# scenes), fetched from PyPI without installing anything. Any PNG will do:
# `spherevo sim --texture A.png --texture B.png ...` takes them in turn per wall.
#
# usage: scripts/photo_flight.sh [SEED] [WORKDIR]
set -euo pipefail
seed=${1:-7}
work=${2:-$(mktemp -d)}
root=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$work"
cd "$work"
if [ ! -f photos/brick.png ]; then
    python3 -m pip download -q --no-deps --dest wheel "scikit-image==0.26.0"
    python3 - <<'PY'
import glob, zipfile, os
os.makedirs("photos", exist_ok=True)
whl = glob.glob("wheel/scikit_image-*.whl")[0]
names = ["brick", "gravel", "coffee", "astronaut", "grass", "motorcycle_left"]
with zipfile.ZipFile(whl) as z:
    for n in names:
        with open(f"photos/{n}.png", "wb") as f:
            f.write(z.read(f"skimage/data/{n}.png"))
PY
fi
cargo build --release --manifest-path "$root/Cargo.toml" -q
bin="$root/target/release/spherevo"
textures=()
for n in brick gravel coffee astronaut grass motorcycle_left; do
    textures+=(--texture "photos/$n.png")
done
"$bin" sim --out "photo-$seed.mcap" --seed "$seed" "${textures[@]}"
"$bin" replay "photo-$seed.mcap" --json --tum est.tum --tum-gt gt.tum --plot trajectory.svg
echo "bag, trajectories and plot in $work"
