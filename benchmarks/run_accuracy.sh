#!/usr/bin/env bash
# The accuracy benchmarks of benchmarks/accuracy.md, exactly as recorded.
#   bash benchmarks/run_accuracy.sh WEIGHTS.pt BASELINE.pt TESTSET_DIR LMO_DIR OUT_DIR
#   PC=pc-weights.pt bash benchmarks/run_accuracy.sh ...   # also the point-cloud model's row
#   FAR=far-testset bash benchmarks/run_accuracy.sh ...     # also the novel set seen from far (build-testset --distance)
# BASELINE.pt "-": no Baseline weights at hand; its rows then come from an earlier run
#   (python benchmarks/make_accuracy_md.py OUT --earlier DIR)
#   ONLY=baselines bash benchmarks/run_accuracy.sh ...      # only the Baseline (and PC=) rows, into OUT_DIR
#     beside the files of an earlier full run of the same WEIGHTS (the model rows are not re-run)
#   ONLY=refined FAR=... bash benchmarks/run_accuracy.sh WEIGHTS - ...  # only the rows that refine (novel, far,
#     lmo-dev without the random shape, the horses), after a change to the refinement alone; then
#     python benchmarks/make_accuracy_md.py OUT_DIR --earlier EARLIER_OUT_DIR for the rest
set -euo pipefail
W=${1:?weights}; B=${2:?baseline weights}; T=${3:?synthetic test set}; L=${4:?lmo-dev}; O=${5:?out dir}
PFS=${PFS:-.venv/bin/pfs}
mkdir -p "$O"
# test-time augmentation (--tta: 4 passes over shape shifts and mirrors with the refinement, 8 without) and
# render-and-compare refinement (--refine) are the defaults of every command; the synthetic rows keep the plain
# error (--symmetry none, as recorded before session 23); SYM=1 adds the novel and far rows with the default
# --symmetry auto (each mesh's detected symmetry: docs/EVAL.md)
if [ -n "${SYM:-}" ]; then
$PFS eval synthetic "$T" --weights "$W" --out "$O/synthetic-mv-symmetry" --json > "$O/synthetic-mv-symmetry.json"
if [ -n "${FAR:-}" ]; then $PFS eval synthetic "$FAR" --weights "$W" --json > "$O/synthetic-mv-far-symmetry.json"; fi
fi
if [ "${ONLY:-}" = "refined" ]; then
$PFS eval synthetic "$T" --symmetry none --weights "$W" --out "$O/synthetic-mv" --json > "$O/synthetic-mv.json"
if [ -n "${FAR:-}" ]; then $PFS eval synthetic "$FAR" --symmetry none --weights "$W" --json > "$O/synthetic-mv-far.json"; fi
/usr/bin/time -f "%e s wall" -o "$O/lmo-time.txt" \
  $PFS eval bop "$L" --objects 1,6,8,10 --min-visib 0.8 --box gt_visib --weights "$W" --out "$O/lmo-dev" --json > "$O/lmo-dev.json"
fi
if [ "${ONLY:-}" != "baselines" ] && [ "${ONLY:-}" != "refined" ]; then
$PFS eval synthetic "$T" --symmetry none --weights "$W" --out "$O/synthetic-mv" --json > "$O/synthetic-mv.json"
$PFS eval synthetic "$T" --symmetry none --weights "$W" --no-refine --json > "$O/synthetic-mv-no-refine.json"
$PFS eval synthetic "$T" --symmetry none --weights "$W" --no-tta --no-refine --json > "$O/synthetic-mv-no-tta.json"
$PFS eval synthetic "$T" --symmetry none --weights "$W" --random-shape --no-refine --out "$O/synthetic-mv-random-shape" --json > "$O/synthetic-mv-random-shape.json"
$PFS eval synthetic "$T" --symmetry none --weights "$W" --bf16 --no-refine --json > "$O/synthetic-mv-bf16.json"
if [ -n "${FAR:-}" ]; then
  $PFS eval synthetic "$FAR" --symmetry none --weights "$W" --json > "$O/synthetic-mv-far.json"
  $PFS eval synthetic "$FAR" --symmetry none --weights "$W" --no-refine --json > "$O/synthetic-mv-far-no-refine.json"
fi
/usr/bin/time -f "%e s wall" -o "$O/lmo-time.txt" \
  $PFS eval bop "$L" --objects 1,6,8,10 --min-visib 0.8 --box gt_visib --weights "$W" \
    --random-shape --out "$O/lmo-dev" --json > "$O/lmo-dev.json"
/usr/bin/time -f "%e s wall" -o "$O/lmo-time-no-refine.txt" \
  $PFS eval bop "$L" --objects 1,6,8,10 --min-visib 0.8 --box gt_visib --weights "$W" --no-refine --json > "$O/lmo-dev-no-refine.json"
fi
if [ "${ONLY:-}" != "baselines" ]; then
for i in 00 01 02 03; do
  $PFS predict samples/photos/horse_$i.jpg samples/horse.obj --weights "$W" --no-overlay \
    --bbox "$(python3 -c "import json;print(','.join(map(str,json.load(open('samples/photos/horse_$i.json'))['bbox'])))")" \
    --json > "$O/horse_$i.json"
done
fi
# The Baseline (no shape: neither views nor a match encoder, so no refinement) on both sets; on lmo-dev
# as the only predictor of its own run, on the same instances as the model's run above
if [ "$B" != "-" ]; then
  $PFS eval synthetic "$T" --symmetry none --weights "$B" --out "$O/synthetic-baseline" --json > "$O/synthetic-baseline.json"
  $PFS eval bop "$L" --objects 1,6,8,10 --min-visib 0.8 --box gt_visib --weights "$B" --json > "$O/lmo-dev-baseline.json"
fi
if [ -n "${PC:-}" ]; then
  $PFS eval synthetic "$T" --symmetry none --weights "$PC" --out "$O/synthetic-pc" --json > "$O/synthetic-pc.json"
fi
