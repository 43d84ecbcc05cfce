#!/usr/bin/env bash
# `make demo`: the main job on the embedded synthetic world, as a user would type it.
#   1. render three synthetic driving sequences in the KITTI odometry layout
#   2. ingest them into a clip store with `ingest kitti`
#   3. train PoseConvGRU on 00 and 01 with 2 Ray Train DDP workers, validating on 02; the loss falls
set -euo pipefail
OUT=${DEMO_OUT:-demo-out}
FRAMES=${DEMO_FRAMES:-240}
EPOCHS=${DEMO_EPOCHS:-6}
rm -rf "$OUT"
mkdir -p "$OUT"

echo "== 1/3 render the synthetic world ($FRAMES frames x 3 sequences, 320x96)"
ingest synth --out "$OUT/kitti" --sequences 3 --frames "$FRAMES" --size 320x96 --seed 0

echo "== 2/3 ingest kitti -> store"
ingest kitti "$OUT/kitti" --out "$OUT/store"

echo "== 3/3 train (configs/cpu-demo.toml, $EPOCHS epochs, 2 Ray Train workers)"
python -m trainer.main --config configs/cpu-demo.toml --store "$OUT/store" --run-dir "$OUT/run" \
  --epochs "$EPOCHS" --workers 2 --set "eval.db=\"$OUT/eval.sqlite\"" 2>&1 | tee "$OUT/train.log"

python - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
rows = [r for r in map(json.loads, open(f"{out}/run/metrics.jsonl")) if r["kind"] == "epoch"]
first, last = rows[0], rows[-1]
print(f"\ntrain loss {first['train_loss']:.4f} -> {last['train_loss']:.4f}; "
      f"val loss {first['val_loss']:.4f} -> {last['val_loss']:.4f} "
      f"(zero-motion baseline {last['val_zero_motion_loss']:.4f})")
from deploy.evaluate.db import EvalDB
db = EvalDB(f"{out}/eval.sqlite")
print("\nKITTI metric per epoch on the held-out sequence (scored by the eval service while training ran):")
for r in db.scores("run"):
    print(f"  epoch {r['epoch']}  {r['sequence']}: t_rel {r['t_rel']:.2f} %  r_rel {r['r_rel']:.2f} deg/100m  ATE {r['ate']:.2f} m")
best = db.best_epoch("run")
if best:
    print(f"  best epoch: {best[0]} (t_rel {best[1]:.2f} %)")
PY

echo "== report (metrics per epoch, baselines, trajectories, errors, loss curves)"
evaluate report "$OUT/run" --db "$OUT/eval.sqlite"

cat <<EOF

demo outputs (all under $OUT/):
  $OUT/kitti/             synthetic sequences 00 01 02 in the KITTI odometry layout (PNG + poses)
  $OUT/store/             the clip store (manifest.json + shards/*/*.arrow)
  $OUT/run/config.toml    the resolved training config
  $OUT/run/metrics.jsonl  per-step and per-epoch losses, throughput, data wait (JSON lines)
  $OUT/run/tensorboard/   the same as TensorBoard event files (tensorboard --logdir $OUT/run)
  $OUT/run/epoch_NNNN/    checkpoints through Ray Train (state.pt: model, optimizer, scheduler,
                          RNG, config; meta.json: epoch, sha256, metrics)
  $OUT/run/eval/          each epoch's trajectory on the held-out sequence (KITTI pose files)
  $OUT/eval.sqlite        the eval database (evaluate serve $OUT/run --db $OUT/eval.sqlite --once)
  $OUT/run/report/report.html  the run's report (open it in a browser; PNG figures beside it)
  $OUT/train.log          the training log
EOF
