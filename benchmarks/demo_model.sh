#!/usr/bin/env bash
# How the bundled demo model (vggt3_jax/demo/model) was made and scored; rerun to reproduce.
# Trains the tiny VGG-T³ from scratch on synthetic rooms, and the same architecture with softmax
# global attention as the baseline, side by side, then scores both and the untrained model on
# held-out rooms. STEPS is what fitted the time budget on the 2-core CPU (both runs share the cores).
# The shipped model is the step-100 checkpoint of the first such run, which (like its softmax twin)
# stopped early on non-finite gradients, since fixed (safe norms in train/losses.py).
set -euo pipefail
STEPS=${STEPS:-220}
OUT=${OUT:-/tmp/vggt3_demo}
python eval.py synthetic "$OUT/train" --scenes 32 --views 24 --size 70 --seed 100
python eval.py synthetic "$OUT/heldout" --scenes 6 --views 24 --size 70 --seed 900
common=(--config tiny --data "$OUT/train" --steps "$STEPS" --views 8 --batch 2 --lr 5e-4 --warmup 100
        --save-every 50 --remat none)
python train.py "${common[@]}" --workdir "$OUT/run_ttt" --export "$OUT/ttt" &
python train.py "${common[@]}" --workdir "$OUT/run_softmax" --mixer softmax --export "$OUT/softmax" &
wait
python -c "import vggt3_jax; vggt3_jax.build_model('tiny_ttt', seed=0).save('$OUT/untrained', overwrite=True)"
for m in ttt softmax untrained; do
  python eval.py run "$OUT"/heldout/* --checkpoint "$OUT/$m" --views 24 --output "$OUT/eval_$m"
done
