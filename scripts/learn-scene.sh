#!/usr/bin/env bash
# The whole learning path on the synthetic room, the run models/RESULTS.md reports:
# render -> train -> evaluate (checkpoint) -> export with the scene index -> evaluate
# (ONNX: Table I and the confidence, against another room and photos) -> serve check.
#
#   scripts/learn-scene.sh                  # 340 epochs (hours on a CPU, minutes on a GPU)
#   EPOCHS=50 INIT=--from-scratch scripts/learn-scene.sh   # a 2-core CPU box without a network
#
# Environment: EPOCHS (340), VARIANT (effloc), RECIPE (effloc; paper: the paper's exactly),
# INIT (effloc.train's default: timm's ImageNet weights; --from-scratch, --init-backbone
# FILE), RUN (runs/synthetic-room), DATA
# (data/synthetic-room), TRAIN_FRAMES (600), TEST_FRAMES (200), VAL_FRAMES (100: the
# validation walk the confidence is calibrated on), OOD (data/room-seed7: another room,
# out-of-scene frames for the confidence's AUROC), VAL_EVERY (1), TRAIN_ARGS (extra
# effloc.train flags). Everything is written under models/.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
scripts/setup.sh --python
PY="$ROOT/.venv/bin/python"
EPOCHS=${EPOCHS:-340}
VARIANT=${VARIANT:-effloc}
RUN=${RUN:-runs/synthetic-room}
DATA=${DATA:-data/synthetic-room}
OOD=${OOD:-data/room-seed7}
cd models
log() { echo "[learn-scene] $*" >&2; }

if [ ! -f "$DATA/ValSplit.txt" ]; then
  # Validation walks come after the test walks: a room rendered before them keeps its
  # train and test frames (rendering is deterministic).
  log "rendering the synthetic room into models/$DATA"
  "$PY" -m effloc.synth --out "$DATA" --format 7scenes \
      --train-frames "${TRAIN_FRAMES:-600}" --test-frames "${TEST_FRAMES:-200}" --val-frames "${VAL_FRAMES:-100}"
fi
if [ ! -f "$OOD/synth.json" ]; then
  log "rendering another room (seed 7) into models/$OOD: frames that are not of the scene"
  "$PY" -m effloc.synth --out "$OOD" --format 7scenes --seed 7 --train-frames 4 --train-walks 1 --test-frames 200
fi
"$PY" -m effloc.data poses --format 7scenes "$DATA" --out "$DATA/poses.csv"

RESUME=()
[ -f "$RUN/last.pth" ] && RESUME=(--resume)
log "training EffLoc $VARIANT for $EPOCHS epochs into models/$RUN"
# The paper applies ColorJitter to RobotCar (weather, time of day); the room's light
# never changes, so it is off here.
# shellcheck disable=SC2086
"$PY" -m effloc.train --format 7scenes --data "$DATA" --out "$RUN" --variant "$VARIANT" \
    --recipe "${RECIPE:-effloc}" --epochs "$EPOCHS" --val-every "${VAL_EVERY:-1}" --no-color-jitter \
    --scene synthetic-room ${INIT:-} "${RESUME[@]}" ${TRAIN_ARGS:-}

log "evaluating the final checkpoint"
"$PY" -m effloc.evaluate "$RUN/last.pth" --format 7scenes --data "$DATA" --out "$RUN/eval-checkpoint" --no-progress
log "exporting, with the scene index (calibrated on the validation walk)"
"$PY" -m effloc.export --checkpoint "$RUN/last.pth" --out "$RUN/effloc.onnx" --data "$DATA" --format 7scenes
log "evaluating the export on ONNX Runtime"
"$PY" -m effloc.evaluate "$RUN/effloc.onnx" --format 7scenes --data "$DATA" --out "$RUN/eval-onnx" \
    --log "$RUN/train_log.csv" --ood "$OOD" --no-progress
log "checking a running effloc serve against the ONNX evaluation"
"$PY" -m effloc.tools.servecheck --model "$RUN/effloc.onnx" --predictions "$RUN/eval-onnx/predictions.csv" \
    --data "$DATA" --binary "$ROOT/target/release/effloc" --frames 8 | tee "$RUN/servecheck.txt"
log "done: models/$RUN (table: models/$RUN/eval-onnx/table.md)"
