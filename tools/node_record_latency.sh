#!/usr/bin/env bash
# The node's latency (last B-scan -> command) over a real ROS master, 70 s
# of physio-seated with the predictive controller: not recorded, recorded
# with every B-scan, recorded with one B-scan per B5-scan. Needs rosmaster
# (Debian's ros-core) and a release build:
#   cargo build --release -p mocomp-cli
#   tools/node_record_latency.sh [OUT_DIR]
set -u
BIN=${MOCOMP_BIN:-$(dirname "$0")/../target/release/mocomp}
D=${1:-out/node-record-latency}
mkdir -p "$D"
PORT=${PORT:-11877}
rosmaster --core -p "$PORT" >/dev/null 2>&1 &
MPID=$!
trap 'kill $MPID 2>/dev/null' EXIT
sleep 2
export ROS_MASTER_URI=http://127.0.0.1:$PORT/
for mode in plain all one-per-scan; do
  rm -f "$D/$mode".*
  "$BIN" twin-node physio-seated --seed 1 --duration 75 --stats "$D/$mode.twin.json" > "$D/$mode.twin.log" 2>&1 &
  TP=$!
  sleep 1
  extra=()
  if [ "$mode" != plain ]; then extra=(--record "$D/$mode.mcap" --record-bscans "$mode"); fi
  "$BIN" node --config physio-seated --controller predictive --duration 70 \
    --stats "$D/$mode.node.json" "${extra[@]}" > "$D/$mode.node.log" 2>&1
  kill -INT "$TP"; wait "$TP"
done
for mode in plain all one-per-scan; do
  python3 - "$D" "$mode" <<'PY'
import json, os, sys
d, mode = sys.argv[1], sys.argv[2]
n = json.load(open(f"{d}/{mode}.node.json"))
t = json.load(open(f"{d}/{mode}.twin.json"))
f = f"{d}/{mode}.mcap"
size = os.path.getsize(f) / 1e6 if os.path.exists(f) else 0.0
print(f"{mode:13} scans {n['scans']} commands {n['commands']} latency p50 {n['latency_ms_p50']:.2f} "
      f"p99 {n['latency_ms_p99']:.2f} ms; twin max {t['max_abs_error_um']:.1f} rms {t['rms_error_um']:.1f} um; "
      f"file {size:.0f} MB")
PY
  grep -h "fell behind" "$D/$mode.node.log" || true
done
