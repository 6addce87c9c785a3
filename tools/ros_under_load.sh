#!/usr/bin/env bash
# The ROS loop tests on a busy machine: `mocomp load` occupies every core
# at normal priority while the tests run at nice 10 (the nodes raise
# themselves where they may); RUNS runs with the load, one without.
#   cargo build --release -p mocomp-cli
#   tools/ros_under_load.sh [RUNS]
set -u
cd "$(dirname "$0")/.."
RUNS=${1:-3}
cargo test -p mocomp-cli --test ros_loop --no-run >/dev/null 2>&1
for i in $(seq 1 "$RUNS"); do
  target/release/mocomp load --seconds 600 >/dev/null 2>&1 &
  LP=$!
  sleep 1
  echo "== run $i, with load"
  /usr/bin/time -f "wall %e s" nice -n 10 cargo test -p mocomp-cli --test ros_loop -- --nocapture 2>&1 \
    | grep -E "over ROS|test result|FAILED|wall"
  kill "$LP"; wait "$LP" 2>/dev/null
done
echo "== without load"
/usr/bin/time -f "wall %e s" nice -n 10 cargo test -p mocomp-cli --test ros_loop -- --nocapture 2>&1 \
  | grep -E "over ROS|test result|FAILED|wall"
