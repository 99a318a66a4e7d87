#!/usr/bin/env bash
# Figures of the bench in containers beside the local launcher: `up` to the first recorded
# state, then a realtime run of DURATION seconds (default 300) of paper-emu-nonsymmetric in
# containers and with `coopcruise emulate`: deadline misses, tick lateness p99, bus
# latency p50/p99. Usage: docker/bench.sh [DURATION]   (after one ./dev compose)
set -euo pipefail
cd "$(dirname "$0")/.."
dur=${1:-300}
PY=.venv/bin/python
export COOPCRUISE_SET="duration_s=$dur" COOPCRUISE_RUN_ID="bench$(date +%s)"
mkdir -p runs
t0=$($PY -c 'import time; print(time.time())')
./dev compose --no-color > runs/bench-compose.out 2>&1 || { tail -20 runs/bench-compose.out >&2; exit 1; }
log=$(ls -t runs/compose/*-"$COOPCRUISE_RUN_ID".mcap | head -1)
figures() {
  $PY - "$1" "$2" <<'PY'
import json, sys
from coopcruise.bus.wire.messages import PlantState, RunMeta
from coopcruise.bus.log.recorder import read_log
from coopcruise.tools.metrics import compute_metrics
from coopcruise.tools.runlog import load_run
path, t_up = sys.argv[1], float(sys.argv[2])
out = {k: compute_metrics(load_run(path))[k] for k in
       ("deadline_misses", "tick_error_ms_p99", "bus_latency_ms_p50", "bus_latency_ms_p99", "synchronized")}
if t_up > 0:
    msgs = list(read_log(path))
    t0 = next(m.msg.t0_unix for m in msgs if isinstance(m.msg, RunMeta))
    first = min(m.log_time_ns for m in msgs if isinstance(m.msg, PlantState)) / 1e9
    out["up_to_first_state_s"] = round(t0 + first - t_up, 2)
print(json.dumps(out))
PY
}
echo "containers: $(figures "$log" "$t0")"
./dev emulate paper-emu-nonsymmetric --set "duration_s=$dur" --quiet --out runs/bench-local.mcap >/dev/null
echo "local launcher: $(figures runs/bench-local.mcap 0)"
