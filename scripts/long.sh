#!/usr/bin/env bash
# `make long`: the long CPU recipe (configs/cpu-long.toml), at most 2 hours on 2 cores from
# rendering to the last epoch.
#   1. render the randomised train-family world: LONG_SEQUENCES short drives (00..), two
#      validation drives (100, 101, each in a look no training drive has), three drives of the
#      held-out world family (900-902: its own textures, objects and camera range), the demo's
#      held-out MCAP log (51, same seed, in the train family: d51), the default demo's own
#      held-out log (51, classic world: c51) and the demo's held-out-family drive (90, same
#      seed: 990)
#   2. ingest them into one store
#   3. train under Ray Train with the eval service scoring validation and the held-out family
#      every epoch (the generalisation split: never selects)
#   4. the report; the per-epoch curve; the chosen epoch on the held-out family, on the demo's
#      held-out logs (d51, c51) and on its drive 90 (990), each beside zero motion, constant
#      velocity and classical VO
# Knobs: LONG_OUT (long-out), LONG_SEED (0), LONG_THREADS (2), LONG_SEQUENCES (96),
# LONG_FRAMES (200), LONG_EPOCHS (the config's), LONG_DATA (reuse a rendered world),
# LONG_LOOKS (a pool of this many looks for the train-family renders: `ingest synth --looks`;
# unset, every drive draws its own look), LONG_SET (more trainer overrides, space-separated
# KEY=VALUE with no space inside a value: a lever of docs/training.md's table, e.g.
# LONG_SET="data.augment.gain_range=0.3 model.width=0.25"), LONG_REUSE=1 (reuse LONG_DATA's
# world even if another generator rendered it: a lever measured on the world of before),
# LONG_SIZE (WIDTHxHEIGHT of the rendered frames and of the model's input, 320x96),
# LONG_WORLD (the family of the train and validation drives: train, or train-roadside with the
# roadside's setback and density drawn too).
set -euo pipefail
OUT=${LONG_OUT:-long-out}
DATA=${LONG_DATA:-$OUT}
SEED=${LONG_SEED:-0}
THREADS=${LONG_THREADS:-2}
SEQS=${LONG_SEQUENCES:-96}
FRAMES=${LONG_FRAMES:-200}
LOOKS=${LONG_LOOKS:-}
SIZE=${LONG_SIZE:-320x96}
WORLD=${LONG_WORLD:-train}
rm -rf "$OUT/run" "$OUT/eval.sqlite" "$OUT/infer" "$OUT/model"
mkdir -p "$OUT" "$DATA"
start=$(date +%s)
train=$(python -c "import json; print(json.dumps([f'{i:02d}' for i in range($SEQS)]))")
# what the world was rendered by and with: a world of another generator or other knobs is
# rendered again, not reused
# (the defaults add nothing: a world rendered before LONG_SIZE and LONG_WORLD keeps its id)
world_id="$(cat ingest/synth/*.py | sha256sum | cut -c1-16) $SEQS $FRAMES ${LOOKS:-own}"
[ "$SIZE" = 320x96 ] || world_id="$world_id $SIZE"
[ "$WORLD" = train ] || world_id="$world_id $WORLD"
made="$(cat "$DATA/store/.long-complete" 2>/dev/null || true)"
if [ -f "$DATA/store/manifest.json" ] && { [ "$made" = "$world_id" ] || { [ "${LONG_REUSE:-}" = 1 ] && [ -f "$DATA/store/.long-complete" ]; }; }; then
  echo "== 1-2/4 reusing the rendered and ingested world in $DATA${LONG_REUSE:+ (LONG_REUSE=1: rendered by ${made:-a generator of before})}"
else
  rm -rf "$DATA/kitti" "$DATA/heldout" "$DATA/logs" "$DATA/demo-logs" "$DATA/store"
  pool=${LOOKS:+--looks $LOOKS}
  echo "== 1/4 render: $SEQS train-family drives x $FRAMES frames, 2 validation, 3 held-out family, 1 log"
  ingest synth --out "$DATA/kitti" --sequences "$SEQS" --frames "$FRAMES" --size $SIZE \
    --seed 1000 --world "$WORLD" $pool --workers 2
  # validation: two drives in looks of their own, outside any training pool (never $pool), so
  # the epoch it chooses is the one that carries to a look never trained on (the config's
  # data.val_unseen_looks refuses a run whose validation shares a training look)
  ingest synth --out "$DATA/kitti" --sequences 2 --frames 500 --size $SIZE --seed 2000 \
    --first-name 100 --world "$WORLD" --workers 2 -q
  ingest synth --out "$DATA/heldout" --world heldout --sequences 3 --frames 600 --size $SIZE \
    --seed 900 --first-name 900 --workers 2
  # the demo's held-out log, byte for byte (scripts/demo.sh renders 50 and 51 from seed 50;
  # with a pool, as DEMO_WORLD=train DEMO_LOOKS=K renders it: 51 takes look 51 % K)
  ingest synth --out "$DATA/logs" --format mcap --sequences 2 --frames 800 --size $SIZE \
    --seed 50 --first-name 50 $pool --workers 2 -q
  echo "== 2/4 ingest"
  ingest kitti "$DATA/kitti" --out "$DATA/store" -q
  ingest kitti "$DATA/heldout" --out "$DATA/store" -q
  # named d51: the train drives 00..95 hold a "51" of their own
  ingest mcap "$DATA/logs/51.mcap" --out "$DATA/store" --sequence d51 -q
  echo "$world_id" > "$DATA/store/.long-complete"
fi
# the demo's held-out-family drive 90, byte for byte (scripts/demo.sh: heldout seed 907, 600
# frames; the held-out family renders as it did before the roadside draws), named 990 here
# (the train drives hold a "90" of their own): scored at the end
if [ ! -f "$DATA/heldout/poses/990.txt" ]; then
  ingest synth --out "$DATA/heldout" --world heldout --sequences 1 --frames 600 --size $SIZE \
    --seed 907 --first-name 990 --workers 2 -q
  ingest kitti "$DATA/heldout" --out "$DATA/store" --sequences 990 -q
fi
# the default demo's own held-out log 51 (the classic world; `make demo` gates on it), byte for
# byte (seed 51 is the second of demo.sh's two logs from seed 50), stored as c51
if [ ! -f "$DATA/demo-logs/51.mcap" ]; then
  rm -rf "$DATA/demo-logs"
  ingest synth --out "$DATA/demo-logs" --format mcap --sequences 1 --frames 800 --size $SIZE \
    --seed 51 --first-name 51 --world classic -q
  ingest mcap "$DATA/demo-logs/51.mcap" --out "$DATA/store" --sequence c51 -q
fi
echo "   rendered and ingested after $(( $(date +%s) - start )) s"

echo "== 3/4 train (configs/cpu-long.toml, seed $SEED, $THREADS threads)"
python -m trainer.main --config configs/cpu-long.toml --store "$DATA/store" --run-dir "$OUT/run" \
  ${LONG_EPOCHS:+--epochs "$LONG_EPOCHS"} --set "eval.db=\"$OUT/eval.sqlite\"" \
  --set "seed=$SEED" --set "runtime.threads=$THREADS" --set "data.train_sequences=$train" \
  --set 'data.val_sequences=["100", "101"]' \
  --set 'data.generalisation_sequences=["900", "901", "902"]' \
  --set 'data.test_sequences=["d51"]' --set "model.image_width=${SIZE%x*}" \
  --set "model.image_height=${SIZE#*x}" ${LONG_SET:+$(printf -- '--set %s ' $LONG_SET)} \
  2>&1 | tee "$OUT/train.log"
echo "   trained after $(( $(date +%s) - start )) s"

echo "== 4/4 report, curve, the chosen epoch on the held-out family and the demo's held-out log"
evaluate report "$OUT/run" --db "$OUT/eval.sqlite"
best=$(python - "$OUT" <<'PY'
import json, sys
from core.evaldb import EvalDB
out = sys.argv[1]
db = EvalDB(f"{out}/eval.sqlite")
rows = db.scores("run")
fmt = lambda v: "-" if v is None else f"{v:.2f}"
print("epoch  split            t_rel %  t_rel % (scale-aligned)  scale fit  r_rel deg/100m", file=sys.stderr)
for e in sorted({r["epoch"] for r in rows}):
    for split in ("validation", "generalisation"):
        rs = [r for r in rows if r["epoch"] == e and r["split"] == split and r["t_rel"] is not None]
        if rs:
            m = lambda k: sum(r[k] for r in rs if r[k] is not None) / max(1, sum(r[k] is not None for r in rs))
            print(f"{e:5d}  {split:15s}  {m('t_rel'):7.2f}  {m('t_rel_scale_aligned'):23.2f}  "
                  f"{m('scale_fit'):9.3f}  {m('r_rel'):14.2f}", file=sys.stderr)
best = db.best_epoch("run")
print(f"best epoch (validation only): {best[0]}", file=sys.stderr)
json.dump([dict(r) for r in rows], open(f"{out}/curve.json", "w"), indent=1)
print(f"epoch_{best[0]:04d}")
PY
)
deploy export "$OUT/run/$best" --format onnx --out "$OUT/model"
for s in 900 901 902; do
  deploy infer "$OUT/model" "$DATA/heldout/sequences/$s" --out "$OUT/infer" -q
  python scripts/demo_compare.py "$DATA/store" "$s" "$OUT/infer/$s.txt" "$train" \
    --json "$OUT/generalisation-$s.json" --generalisation
done
deploy infer "$OUT/model" "$DATA/heldout/sequences/990" --out "$OUT/infer" -q
python scripts/demo_compare.py "$DATA/store" 990 "$OUT/infer/990.txt" "$train" \
  --json "$OUT/generalisation-90.json" --generalisation
deploy infer "$OUT/model" "$DATA/demo-logs/51.mcap" --out "$OUT/infer/c51" -q
python scripts/demo_compare.py "$DATA/store" c51 "$OUT/infer/c51/51.txt" "$train" \
  --json "$OUT/heldout-c51.json" || true  # the demo's gate on its own log, reported here
deploy infer "$OUT/model" "$DATA/logs/51.mcap" --out "$OUT/infer" -q
python scripts/demo_compare.py "$DATA/store" d51 "$OUT/infer/51.txt" "$train" \
  --json "$OUT/heldout-51.json" || true  # the demo's gate, reported here, not this recipe's
echo "long recipe: $(( $(date +%s) - start )) s in all (target: at most 7200 s)"
