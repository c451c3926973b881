#!/usr/bin/env bash
# Do two builds of sonocal give the same answers? For a change that must not change behaviour
# (a reorganisation, a refactor): runs both binaries on the same jobs and compares every file
# they write, byte for byte, once the output folder's own name is taken out of the text.
#
# Usage: scripts/same_outputs.sh OLD_BINARY NEW_BINARY OUT_FOLDER
#   e.g. git worktree add ../old <commit> && (cd ../old && cargo build --release)
#        scripts/same_outputs.sh ../old/target/release/sonocal target/release/sonocal target/same
# Jobs: demo on the CPU and on the GPU (lavapipe will do), a pulse-echo simulation (every frame's
# PNG), calibrate with both detectors (+ the ITK and PNG export), nwire and compare on the PLUS
# recordings in tests/data/plus, the paper's example, convert to a sequence file. Left out of the
# comparison: lines naming the demo's temporary dataset folder (named by its process id) and the
# demo's "demo finished in … s".
set -euo pipefail
[ $# -eq 3 ] || { sed -n 2,12p "$0"; exit 2; }
here=$(cd "$(dirname "$0")/.." && pwd)
plus="$here/tests/data/plus"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"

run() {
    local bin=$1 out=$2
    rm -rf "$out"
    mkdir -p "$out"
    "$bin" demo --backend cpu --out "$out/demo_cpu" >"$out/demo_cpu.txt"
    "$bin" demo --backend gpu --out "$out/demo_gpu" >"$out/demo_gpu.txt" 2>&1
    "$bin" simulate --echo pulse,mhz=4,gain=45,speckle=0.5 --cycles 2 --lag 0.01 "$out/sim" >/dev/null
    # calibrate exits 3 when its verdict is `fail` (the paper's ORB path often is): still compared.
    "$bin" calibrate "$out/sim" --backend cpu --json "$out/cal.json" --export "$out/export" >"$out/cal.txt" || [ $? -eq 3 ]
    "$bin" calibrate "$out/sim" --backend cpu --detector orb --fitness paper --rotation paper \
        --json "$out/cal_orb.json" >"$out/cal_orb.txt" || [ $? -eq 3 ]
    "$bin" convert "$out/sim" "$out/sim.igs.mha" >/dev/null
    "$bin" nwire --config "$plus/PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml" \
        --calibration "$plus/fCal_Test_Calibration_3NWires.igs.mha" \
        --validation "$plus/fCal_Test_Validation_3NWires.igs.mha" \
        --baseline "$plus/FreehandCalibration3NWires.results.xml" --json "$out/nwire.json" >"$out/nwire.txt"
    "$bin" compare --plus "$plus" --json "$out/compare.json" >"$out/compare.txt"
    "$bin" paper >"$out/paper.txt"
}

run "$1" "$3/old"
run "$2" "$3/new"

skip='sonocal-demo-[0-9]|^demo finished in [0-9.]+ s$'
same=0
differ=0
while IFS= read -r f; do
    a=$(sed "s#$3/old#OUT#g" "$3/old/$f" | grep -avE "$skip" | sha256sum)
    b=$(sed "s#$3/new#OUT#g" "$3/new/$f" | grep -avE "$skip" | sha256sum)
    if [ "$a" = "$b" ]; then
        same=$((same + 1))
    else
        differ=$((differ + 1))
        echo "differs: $f"
    fi
done < <(cd "$3/old" && find . -type f | sort)
extra=$(diff <(cd "$3/old" && find . -type f | sort) <(cd "$3/new" && find . -type f | sort) || true)
[ -z "$extra" ] || { echo "the two wrote different files:"; echo "$extra"; differ=$((differ + 1)); }
echo "$same files the same, $differ differ"
[ "$differ" -eq 0 ]
