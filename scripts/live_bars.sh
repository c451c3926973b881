#!/usr/bin/env bash
# The live engine's resource bars, measured on this machine (not a test: they take
# minutes and measure memory). Prints one line per bar.
#
#   scripts/live_bars.sh [SONOCAL_BINARY] [FLOOD_SECONDS] [CHURNS]
#
# 1. `serve` under a tracker flood (`acquire --simulate --poses --rate max`, no frames, enough
#    repeats to last) for
#    FLOOD_SECONDS (default 600): serve's largest resident set, sampled each second.
# 2. `serve --igtl-listen` under `ulimit -n 256`: CHURNS (default 10 000) clients that
#    connect and close at once, then a client that reads while a recording is acquired:
#    it must get both transforms of every solved phase.
#
# Everything it starts is stopped, and its scratch folder removed, however it ends.
set -euo pipefail
bin=${1:-target/release/sonocal}
flood_s=${2:-600}
churns=${3:-10000}
bin=$(realpath "$bin")
work=$(mktemp -d "${TMPDIR:-/tmp}/sonocal-bars-XXXXXX")
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  sleep 1
  for p in "${pids[@]}"; do kill -KILL "$p" 2>/dev/null || true; done
  rm -rf "$work"
}
trap cleanup EXIT
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp}

"$bin" simulate "$work/ds" --cycles 1 >/dev/null

rss_kb() { awk '/^VmRSS/ {print $2}' "/proc/$1/status" 2>/dev/null || echo 0; }

# 1. The tracker flood.
svc="sonocal-bars-flood-$$"
"$bin" serve "$work/ds" --service "$svc" 2>"$work/serve1.log" &
serve=$!; pids+=("$serve")
until grep -q "waiting on" "$work/serve1.log"; do sleep 0.1; done
"$bin" acquire --simulate --poses --rate max --repeat 4000000 --service "$svc" 2>/dev/null &
acq=$!; pids+=("$acq")
max=0; start=$(rss_kb "$serve")
for _ in $(seq "$flood_s"); do
  sleep 1
  kill -0 "$serve" 2>/dev/null || { echo "flood: serve died"; tail -3 "$work/serve1.log"; exit 1; }
  r=$(rss_kb "$serve"); (( r > max )) && max=$r
done
kill -TERM "$acq" 2>/dev/null || true; wait "$acq" 2>/dev/null || true
kill -TERM "$serve"; wait "$serve" || true
echo "flood: ${flood_s} s of tracker samples at max rate: serve's resident set ${start} kB at the start, at most ${max} kB"
grep "^serve: .* frames" "$work/serve1.log" | tail -1

# 2. Client churn under 256 descriptors, then a reading client.
svc="sonocal-bars-churn-$$"
bash -c "ulimit -n 256; exec \"$bin\" serve \"$work/ds\" --service $svc --estimate none --igtl-listen 0" 2>"$work/serve2.log" &
serve=$!; pids+=("$serve")
until grep -q "waiting on" "$work/serve2.log"; do sleep 0.1; done
port=$(sed -n 's/.*OpenIGTLink results on .*:\([0-9]*\)$/\1/p' "$work/serve2.log" | head -1)
python3 - "$port" "$churns" <<'EOF'
import socket, sys
port, n = int(sys.argv[1]), int(sys.argv[2])
for _ in range(n):
    s = socket.create_connection(("127.0.0.1", port))
    s.close()
EOF
echo "churn: $churns connect/close done; serve holds $(ls /proc/$serve/fd | wc -l) descriptors and $(ls /proc/$serve/task | wc -l) threads"
python3 - "$port" >"$work/reader.out" <<'EOF' &
import socket, struct, sys
s = socket.create_connection(("127.0.0.1", int(sys.argv[1])))
n = 0
def take(k):
    b = b""
    while len(b) < k:
        c = s.recv(k - len(b))
        if not c:
            raise EOFError
        b += c
    return b
try:
    while True:
        h = take(58)
        kind = h[2:14].rstrip(b"\0").decode()
        size = struct.unpack(">Q", h[42:50])[0]
        take(size)
        n += kind == "TRANSFORM"
except EOFError:
    pass
print(n)
EOF
reader=$!; pids+=("$reader")
sleep 0.5
"$bin" acquire "$work/ds" --rate 4 --service "$svc" 2>/dev/null
sleep 2
kill -TERM "$serve"; wait "$serve" || true
wait "$reader" || true
got=$(cat "$work/reader.out")
phases=$(grep "^serve: .* frames" "$work/serve2.log" | tail -1 | sed 's/.* \([0-9]*\) phases.*/\1/')
echo "churn: the reading client got $got transforms for $phases phases (2 each expected)"
grep "OpenIGTLink:" "$work/serve2.log" | tail -1
