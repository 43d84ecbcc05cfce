#!/usr/bin/env bash
# `make seeds`: the demo trained under N seeds on one rendered world; one row per seed.
#   SEEDS="0 1 2" (default) or SEEDS="0 1 2 3 4"; DEMO_THREADS=1 reruns them with another
#   torch thread count per worker (other float results: the check that a pass is not luck).
# Each seed is a whole `make demo` run (train under Ray Train, eval service, report, ONNX
# export, deploy infer on the held-out log, the gate) in seeds-out/seed-N/; the world is
# rendered and ingested once, in seeds-out/data/. Exit 1 if any seed fails its gate.
# Do not run the test suite beside it: its Ray tests call `ray stop`, which ends every Ray
# instance on the machine, this one's too.
set -uo pipefail
OUT=${SEEDS_OUT:-seeds-out}
SEEDS=${SEEDS:-0 1 2}
mkdir -p "$OUT"
status=0
# SEEDS_TABLE_ONLY=1: print the table of the runs already in $OUT, train nothing.
[ "${SEEDS_TABLE_ONLY:-0}" = 1 ] && SEEDS_RUN="" || SEEDS_RUN=$SEEDS
for s in $SEEDS_RUN; do
  t0=$(date +%s)
  DEMO_OUT="$OUT/seed-$s" DEMO_DATA="$OUT/data" DEMO_SEED=$s bash scripts/demo.sh \
    >"$OUT/seed-$s.log" 2>&1
  rc=$?
  echo "$s $rc $(( $(date +%s) - t0 ))" >>"$OUT/runs.txt"
  [ $rc -eq 0 ] || status=1
  echo "seed $s: exit $rc in $(( $(date +%s) - t0 )) s (log $OUT/seed-$s.log)"
done
python - "$OUT" $SEEDS <<'PY'
import json, sys
from pathlib import Path
out, seeds = Path(sys.argv[1]), sys.argv[2:]
print(f"\n{'seed':>4} {'best':>4}  {'val t_rel':>9} {'val r_rel':>9}  {'held t_rel':>10} "
      f"{'held r_rel':>10}  {'cv t_rel':>8} {'classical':>9}  gate   validation t_rel per epoch")
for s in seeds:
    d = out / f"seed-{s}"
    try:
        val = json.loads((d / "validation.json").read_text())
        held = json.loads((d / "heldout.json").read_text())
    except (OSError, ValueError):
        print(f"{s:>4}  (no result: see {d}.log)")
        continue
    best = val["best_epoch"]
    # The curve holds the generalisation test's rows too (split 'generalisation'): not these.
    curve_rows = [r for r in val["curve"] if r.get("split", "validation") == "validation"]
    row = next(r for r in curve_rows if r["epoch"] == best)
    m = held["scores"]["PoseConvGRU (deploy infer)"]
    cv, vo = held["scores"]["constant velocity"], held["scores"]["classical vo"]
    curve = " ".join(f"{r['t_rel']:.1f}" for r in curve_rows)
    print(f"{s:>4} {best:>4}  {row['t_rel']:9.2f} {row['r_rel']:9.2f}  {m['t_rel']:10.2f} "
          f"{m['r_rel']:10.2f}  {cv['t_rel']:8.2f} {vo['t_rel']:9.2f}  "
          f"{'pass' if held['pass'] else 'FAIL':5}  {curve}")
PY
exit $status
