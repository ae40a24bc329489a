#!/usr/bin/env bash
# Pilot runs that sized suites/cpu.toml (docs/results.md, "Pilots"). One torch thread each (OMP_NUM_THREADS=1);
# every run writes its run directory under $PILOT_OUT and one line to $PILOT_OUT/pilots.txt with its wall and CPU
# seconds (on the shared machine a pilot gets a fraction of a core, so CPU time is what transfers to another machine).
# usage: bench/cpu_pilots.sh NAME [modfl train options...]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${PILOT_OUT:-/tmp/modfl-pilots}
mkdir -p "$out"
name=$1; shift
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
/usr/bin/time -f "%e %U %S" -o "$out/$name.time" \
  .venv/bin/modfl train --out "$out" --name "$name" --json "$@" > "$out/$name.summary.json" 2> "$out/$name.log"
read -r wall user sys < "$out/$name.time"
echo "$name wall ${wall} s cpu $(echo "$user + $sys" | bc) s load $(cut -d' ' -f1-3 /proc/loadavg)" >> "$out/pilots.txt"
