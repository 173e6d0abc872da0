#!/usr/bin/env bash
# The peers side by side (issue 5, item 2; DESIGN §7): paravol, VTK's
# vtkFixedPointVolumeRayCastMapper and VolPack's preclassified shear-warp on
# one case, in one run, one after the other (never at the same time):
# capsid 256^3 u8 -> 256x256, opacity 0.01 per voxel, trilinear + Phong
# shading, an orthographic orbit about y in 1 degree steps at 20 degrees
# elevation, FRAMES measured frames after WARMUP warm-up frames.
#
# Prints a table (renderer, ms/frame median (p10-p90), paravol's speed ratio
# to it), writes bench/peers/results.json and copies the first frames to
# docs/peers/. Not run in CI. Run on a quiet machine: timings are wall time.
#
#   bash bench/peers/run.sh            # runs setup.sh first (idempotent)
#   FRAMES=24 WARMUP=3 THREADS=2 bash bench/peers/run.sh
#   PARAVOL=target/release/paravol bash bench/peers/run.sh   # skip the build (development only)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
out="$here/out"
frames=${FRAMES:-24}
warmup=${WARMUP:-3}
threads=${THREADS:-2}
if ((frames < 10)); then
    echo "run: FRAMES must be at least 10" >&2
    exit 2
fi
mkdir -p "$out" "$root/docs/peers"

bash "$here/setup.sh"
py="$here/.venv/bin/python"
load_before=$(cut -d' ' -f1-3 /proc/loadavg)

if [[ -n "${PARAVOL:-}" ]]; then
    paravol="$(realpath "$PARAVOL")"
    echo "run: using $paravol as it is (PARAVOL set: no build)"
else
    echo "run: building paravol (release)"
    (cd "$root" && cargo build --release --quiet --bin paravol)
    paravol="$root/target/release/paravol"
fi

echo "run: producing the raw volume"
"$paravol" convert --scene capsid --size 256 --verify "$out/capsid256.pvs"
sha=$("$paravol" info --json "$out/capsid256.pvs" | "$py" -c 'import json,sys; print(json.load(sys.stdin)["sha256"])')
"$py" "$here/pvs_to_raw.py" "$out/capsid256.pvs" "$out/capsid256.raw" --expect-sha256 "$sha"

echo "run: paravol bench render (its capsid256 a0.01 trilinear+shading case is the one compared)"
"$paravol" bench render --json --frames "$frames" --warmup "$warmup" >"$out/paravol_bench.json"
echo "run: paravol's first frame"
rm -rf "$out/paravol"
# One pixel per voxel, as the bench and the peers: the old framing, asked for
# explicitly now that the default fits the bounding sphere (issue 12).
"$paravol" render --scene capsid --size 256 --image 256x256 --frames 1 --zoom 1.02 \
    --framing extent --elevation 20 --interp trilinear --shading on --tf "$here/seed_tf.toml" \
    --out "$out/paravol" --no-gif >/dev/null

echo "run: VolPack"
cc -O2 -o "$out/volpack_bench" "$here/volpack_bench.c" -lvolpack -lm
"$out/volpack_bench" "$out/capsid256.raw" 256 256 256 --image 256 --frames "$frames" \
    --warmup "$warmup" --start 0 --step 1 --elevation 20 --alpha 0.01 \
    --png "$out/volpack.png" >"$out/volpack.json"

echo "run: VTK"
VTK_DEFAULT_OPENGL_WINDOW=vtkOSOpenGLRenderWindow "$py" "$here/vtk_bench.py" "$out/capsid256.raw" \
    --image 256 --frames "$frames" --warmup "$warmup" --threads "$threads" --start 0 --step 1 \
    --elevation 20 --alpha 0.01 --png "$out/vtk.png" >"$out/vtk.json"

load_after=$(cut -d' ' -f1-3 /proc/loadavg)
cp "$out/paravol/frame_0000.png" "$root/docs/peers/paravol.png"
cp "$out/vtk.png" "$root/docs/peers/vtk.png"
# The harness writes uncompressed PNG; store it compressed.
"$py" -c 'import sys, vtk
r = vtk.vtkPNGReader(); r.SetFileName(sys.argv[1])
w = vtk.vtkPNGWriter(); w.SetFileName(sys.argv[2]); w.SetInputConnection(r.GetOutputPort()); w.Write()' \
    "$out/volpack.png" "$root/docs/peers/volpack.png"
"$py" "$here/report.py" --out "$here/results.json" --paravol "$out/paravol_bench.json" \
    --vtk "$out/vtk.json" --volpack "$out/volpack.json" --sha256 "$sha" \
    --load-before "$load_before" --load-after "$load_after" --root "$root"
