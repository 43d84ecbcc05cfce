#!/usr/bin/env bash
# `make demo`: the whole system on the embedded synthetic world, as a user would type it.
#   1. render synthetic driving sequences: KITTI-layout folders and MCAP camera logs
#   2. ingest them into one clip store (`ingest kitti` and `ingest mcap`)
#   3. train PoseConvGRU with 2 Ray Train DDP workers; the eval service scores every epoch
#   4. the run's report (metrics per epoch, baselines, trajectories, errors, loss curves)
#   5. export the best epoch as an ONNX package
#   6. `deploy infer` on a held-out MCAP log (never seen in training or model selection),
#      writing KITTI / TUM / Foxglove MCAP outputs, then the model against the baselines
set -euo pipefail
OUT=${DEMO_OUT:-demo-out}
SEQS=${DEMO_SEQUENCES:-24}       # short KITTI-layout training sequences: many worlds, not long ones
FRAMES=${DEMO_FRAMES:-160}       # frames per training sequence (10 Hz)
LONG=${DEMO_LONG_FRAMES:-400}    # frames of the validation sequence (>= 100 m for the KITTI metric)
LOGS=${DEMO_LOG_FRAMES:-800}     # frames of each MCAP log: the held-out one spans several 100 m
EPOCHS=${DEMO_EPOCHS:-6}
rm -rf "$OUT"
mkdir -p "$OUT"
start=$(date +%s)
last=$((SEQS - 1))
train=$(python -c "import json; print(json.dumps([f'{i:02d}' for i in range($SEQS)] + ['50']))")

echo "== 1/6 render the synthetic world: $SEQS + 1 KITTI-layout sequences, 2 MCAP logs (320x96)"
ingest synth --out "$OUT/kitti" --sequences "$SEQS" --frames "$FRAMES" --size 320x96 --seed 0 --workers 2
ingest synth --out "$OUT/kitti" --sequences 1 --frames "$LONG" --size 320x96 --seed "$SEQS" \
  --first-name "$SEQS" -q
ingest synth --out "$OUT/logs" --format mcap --sequences 2 --frames "$LOGS" --size 320x96 \
  --seed 50 --first-name 50 --workers 2

echo "== 2/6 ingest kitti + ingest mcap -> one store (validation: $SEQS; 51.mcap is held out)"
ingest kitti "$OUT/kitti" --out "$OUT/store"
ingest mcap "$OUT/logs/50.mcap" --out "$OUT/store"

echo "== 3/6 train (configs/cpu-demo.toml, $EPOCHS epochs, 2 Ray Train workers, eval service on)"
python -m trainer.main --config configs/cpu-demo.toml --store "$OUT/store" --run-dir "$OUT/run" \
  --epochs "$EPOCHS" --workers 2 --set "eval.db=\"$OUT/eval.sqlite\"" \
  --set "data.train_sequences=$train" --set "data.val_sequences=[\"$(printf %02d "$SEQS")\"]" \
  2>&1 | tee "$OUT/train.log"

best=$(python - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
rows = [r for r in map(json.loads, open(f"{out}/run/metrics.jsonl")) if r["kind"] == "epoch"]
first, last = rows[0], rows[-1]
print(f"\ntrain loss {first['train_loss']:.4f} -> {last['train_loss']:.4f}; "
      f"val loss {first['val_loss']:.4f} -> {last['val_loss']:.4f} "
      f"(zero-motion baseline {last['val_zero_motion_loss']:.4f})", file=sys.stderr)
from deploy.evaluate.db import EvalDB
db = EvalDB(f"{out}/eval.sqlite")
print("\nKITTI metric per epoch on the validation sequence (scored while training ran):", file=sys.stderr)
fmt = lambda v: "n/a" if v is None else f"{v:.2f}"
for r in db.scores("run"):
    print(f"  epoch {r['epoch']}  {r['sequence']}: t_rel {fmt(r['t_rel'])} %  "
          f"r_rel {fmt(r['r_rel'])} deg/100m  ATE {fmt(r['ate'])} m", file=sys.stderr)
best = db.best_epoch("run")
if best is None:  # no t_rel (a validation path shorter than 100 m): the last epoch
    best = (last["epoch"], None)
print(f"  best epoch: {best[0]} (t_rel {fmt(best[1])} %)", file=sys.stderr)
print(f"epoch_{best[0]:04d}")
PY
)

echo "== 4/6 report (metrics per epoch, baselines, trajectories, errors, loss curves)"
evaluate report "$OUT/run" --db "$OUT/eval.sqlite"

echo "== 5/6 export the best epoch ($best) as ONNX"
deploy export "$OUT/run/$best" --format onnx --out "$OUT/model"

echo "== 6/6 deploy infer on the held-out MCAP log 51.mcap"
deploy infer "$OUT/model" "$OUT/logs/51.mcap" --out "$OUT/infer" --mcap-out
python scripts/demo_compare.py "$OUT/store" "$OUT/logs/51.mcap" "$OUT/infer/51.txt" "$train"

cat <<EOF

demo outputs (all under $OUT/), $(( $(date +%s) - start )) s:
  $OUT/kitti/             synthetic sequences 00..$(printf %02d "$SEQS") in the KITTI odometry layout
  $OUT/logs/50.mcap       a synthetic MCAP camera log (JPEG + pose topic + calibration), ingested
  $OUT/logs/51.mcap       the held-out MCAP log deploy infer ran on
  $OUT/store/             the clip store (manifest.json + shards/*/*.arrow)
  $OUT/run/config.toml    the resolved training config
  $OUT/run/metrics.jsonl  per-step and per-epoch losses, throughput, data wait (JSON lines)
  $OUT/run/tensorboard/   the same as TensorBoard event files (tensorboard --logdir $OUT/run)
  $OUT/run/epoch_NNNN/    checkpoints through Ray Train (state.pt + meta.json with sha256)
  $OUT/eval.sqlite        the eval database (evaluate serve $OUT/run --db $OUT/eval.sqlite --once)
  $OUT/run/report/report.html  the run's report (open it in a browser; PNG figures beside it)
  $OUT/model/             the exported ONNX package (model.onnx + model.json)
  $OUT/infer/51.txt, 51.tum    the held-out trajectory (KITTI and TUM formats)
  $OUT/infer/51.mcap      camera + /vo/pose, /tf, /vo/path: open it in Foxglove
  $OUT/infer/summary.json frames, skipped frames, frames/s, KITTI metrics
  $OUT/train.log          the training log
EOF
