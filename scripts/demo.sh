#!/usr/bin/env bash
# `make demo`: the whole system on the embedded synthetic world, as a user would type it.
#   1. render synthetic driving sequences: KITTI-layout folders and MCAP camera logs
#   2. ingest them into one clip store (`ingest kitti` and `ingest mcap`)
#   3. train PoseConvGRU under Ray Train (1 worker, 2 threads); the eval service scores every epoch
#   4. the run's report (metrics per epoch, baselines, trajectories, errors, loss curves)
#   5. export the best epoch (chosen on validation only) as an ONNX package
#   6. `deploy infer` on a held-out MCAP log (never seen in training or model selection),
#      writing KITTI / TUM / Foxglove MCAP outputs, then the model against the baselines; the
#      gate (exit 1): t_rel at most half of constant velocity's, r_rel below both baselines;
#      and on a sequence of the held-out world family (`ingest synth --world heldout`: its own
#      textures, objects and camera range), printed as the generalisation test (not gated)
# The training worlds: DEMO_WORLD (default classic, the unrandomised world). With
# DEMO_WORLD=train (the randomised family) the demo's epochs learn a per-look speed prior and
# no rotation (many looks, not the hills, since the renderer drew far hills right), the gate
# fails and the run takes over 15 minutes (docs/training.md, "The hills were a renderer
# bug"). DEMO_LOOKS=4 with it (24 drives in 4 looks) learns rotation and passes the gate's
# r_rel lines on log 51, not yet its t_rel line ("A pool of looks"): issue 12 is open.
# Knobs (environment): DEMO_SEED (training seed, 0), DEMO_THREADS (torch threads per worker:
# another count shifts the float results), DEMO_DATA (a folder holding rendered + ingested
# data from an earlier demo: reused, as scripts/seeds.sh does), DEMO_EPOCHS, DEMO_OUT, DEMO_SET
# (extra config assignments, space-separated: DEMO_SET="optim.lr=1e-4 data.max_skip=1").
set -euo pipefail
OUT=${DEMO_OUT:-demo-out}
DATA=${DEMO_DATA:-$OUT}          # kitti/, logs/, store/ (rendered and ingested here if missing)
SEED=${DEMO_SEED:-0}
THREADS=${DEMO_THREADS:-2}
SEQS=${DEMO_SEQUENCES:-24}       # short KITTI-layout training sequences: many worlds, not long ones
FRAMES=${DEMO_FRAMES:-160}       # frames per training sequence (10 Hz)
LONG=${DEMO_LONG_FRAMES:-400}    # frames of the validation sequence (>= 100 m for the KITTI metric)
LOGS=${DEMO_LOG_FRAMES:-800}     # frames of each MCAP log: the held-out one spans several 100 m
WORLD=${DEMO_WORLD:-classic}     # world family of the training, validation and gate sequences
HELD=${DEMO_HELDOUT_FRAMES:-600} # frames of the held-out-family sequence 90 (generalisation test)
LOOKS=${DEMO_LOOKS:-}            # with DEMO_WORLD=train: a pool of this many looks (ingest synth --looks)
EPOCHS=${DEMO_EPOCHS:-6}
rm -rf "$OUT"
mkdir -p "$OUT" "$DATA"
start=$(date +%s)
last=$((SEQS - 1))
train=$(python -c "import json; print(json.dumps([f'{i:02d}' for i in range($SEQS)] + ['50']))")

if [ -f "$DATA/store/manifest.json" ] && [ -f "$DATA/store/.demo-complete" ]; then
  echo "== 1-2/6 reusing the rendered and ingested world in $DATA"
else
  rm -rf "$DATA/kitti" "$DATA/logs" "$DATA/heldout" "$DATA/store"
  echo "== 1/6 render the synthetic world ($WORLD): $SEQS + 1 KITTI-layout sequences, 2 MCAP logs, 1 held-out-family sequence (320x96)"
  pool=${LOOKS:+--looks $LOOKS}
  ingest synth --out "$DATA/kitti" --sequences "$SEQS" --frames "$FRAMES" --size 320x96 --seed 0 \
    --world "$WORLD" $pool --workers 2
  ingest synth --out "$DATA/kitti" --sequences 1 --frames "$LONG" --size 320x96 --seed "$SEQS" \
    --first-name "$SEQS" --world "$WORLD" $pool --workers 2 -q
  ingest synth --out "$DATA/logs" --format mcap --sequences 2 --frames "$LOGS" --size 320x96 \
    --seed 50 --first-name 50 --world "$WORLD" $pool --workers 2
  # seed 907: a held-out drive that turns (229 degrees of yaw over 446 m in 600 frames; seed
  # 900's drive is straight, so its r_rel could not show rotation generalising)
  ingest synth --out "$DATA/heldout" --world heldout --sequences 1 --frames "$HELD" \
    --size 320x96 --seed 907 --first-name 90 --workers 2

  echo "== 2/6 ingest kitti + ingest mcap -> one store (train 00-$last + 50, validation $SEQS, test 51)"
  ingest kitti "$DATA/kitti" --out "$DATA/store"
  ingest mcap "$DATA/logs/50.mcap" --out "$DATA/store"
  # The held-out log goes in too, as the run's *test* sequence: in no training or validation
  # list, scored only after training (report, baselines incl. classical VO on its frames).
  ingest mcap "$DATA/logs/51.mcap" --out "$DATA/store" -q
  # The held-out world family: scored every epoch beside validation, never selecting.
  ingest kitti "$DATA/heldout" --out "$DATA/store" -q
  touch "$DATA/store/.demo-complete"
fi

echo "== 3/6 train (configs/cpu-demo.toml, $EPOCHS epochs, seed $SEED, Ray Train: 1 worker x $THREADS threads, eval service on)"
python -m trainer.main --config configs/cpu-demo.toml --store "$DATA/store" --run-dir "$OUT/run" \
  --epochs "$EPOCHS" --set "eval.db=\"$OUT/eval.sqlite\"" --set "seed=$SEED" \
  --set "runtime.threads=$THREADS" ${DEMO_SET:+$(printf -- '--set %s ' $DEMO_SET)} \
  --set "data.train_sequences=$train" --set "data.val_sequences=[\"$(printf %02d "$SEQS")\"]" \
  --set 'data.test_sequences=["51"]' --set 'data.generalisation_sequences=["90"]' \
  2>&1 | tee "$OUT/train.log"

best=$(python - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
rows = [r for r in map(json.loads, open(f"{out}/run/metrics.jsonl")) if r["kind"] == "epoch"]
first, last = rows[0], rows[-1]
print(f"\ntrain loss {first['train_loss']:.4f} -> {last['train_loss']:.4f}; "
      f"val loss {first['val_loss']:.4f} -> {last['val_loss']:.4f} "
      f"(zero-motion baseline {last['val_zero_motion_loss']:.4f})", file=sys.stderr)
from core.evaldb import EvalDB
db = EvalDB(f"{out}/eval.sqlite")
print("\nKITTI metric per epoch on the validation sequence and the held-out-family sequence "
      "(generalisation test; scored while training ran, never selecting):", file=sys.stderr)
fmt = lambda v: "n/a" if v is None else f"{v:.2f}"
curve = []
for r in db.scores("run"):
    tag = " (generalisation)" if r["split"] == "generalisation" else ""
    print(f"  epoch {r['epoch']}  {r['sequence']}{tag}: t_rel {fmt(r['t_rel'])} % "
          f"(scale-aligned {fmt(r['t_rel_scale_aligned'])} %, scale fit x{fmt(r['scale_fit'])})  "
          f"r_rel {fmt(r['r_rel'])} deg/100m  ATE {fmt(r['ate'])} m", file=sys.stderr)
    curve.append({k: r[k] for k in ("epoch", "sequence", "t_rel", "r_rel", "ate",
                                    "t_rel_scale_aligned", "scale_fit", "split")})
best = db.best_epoch("run")
if best is None:  # no t_rel (a validation path shorter than 100 m): the last epoch
    best = (last["epoch"], None)
print(f"  best epoch (validation): {best[0]} (t_rel {fmt(best[1])} %)", file=sys.stderr)
json.dump({"curve": curve, "best_epoch": best[0]}, open(f"{out}/validation.json", "w"), indent=1)
print(f"epoch_{best[0]:04d}")
PY
)

echo "== 4/6 report (metrics per epoch, baselines, trajectories, errors, loss curves)"
evaluate report "$OUT/run" --db "$OUT/eval.sqlite"

echo "== 5/6 export the best epoch ($best) as ONNX"
deploy export "$OUT/run/$best" --format onnx --out "$OUT/model"

echo "== 6/6 deploy infer on the held-out MCAP log 51.mcap"
deploy infer "$OUT/model" "$DATA/logs/51.mcap" --out "$OUT/infer" --mcap-out
deploy infer "$OUT/model" "$DATA/heldout/sequences/90" --out "$OUT/infer" -q
python scripts/demo_compare.py "$DATA/store" 90 "$OUT/infer/90.txt" "$train" \
  --json "$OUT/generalisation.json" --generalisation
python scripts/demo_compare.py "$DATA/store" 51 "$OUT/infer/51.txt" "$train" \
  --json "$OUT/heldout.json"

cat <<EOF

demo outputs (under $OUT/; the world under $DATA/), $(( $(date +%s) - start )) s:
  $DATA/kitti/            synthetic sequences 00..$(printf %02d "$SEQS") in the KITTI odometry layout
  $DATA/logs/50.mcap      a synthetic MCAP camera log (JPEG + pose topic + calibration), trained on
  $DATA/logs/51.mcap      the held-out MCAP log deploy infer ran on (the store's test sequence 51)
  $DATA/store/            the clip store (manifest.json + shards/*/*.arrow)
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
  $OUT/validation.json    the validation curve (t_rel, r_rel per epoch) and the chosen epoch
  $OUT/heldout.json       the held-out scores of the model and the baselines, and the gate
  $OUT/generalisation.json  the same on held-out-family sequence 90 (the generalisation test)
  $DATA/heldout/          sequence 90 of the held-out world family (KITTI layout)
EOF
