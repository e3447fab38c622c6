#!/usr/bin/env bash
# How the bundled demo model (vggt3_jax/demo/model) was made and scored; rerun to reproduce.
# Trains the tiny VGG-T³ from scratch on synthetic rooms, and the same architecture with softmax
# global attention as the baseline, side by side (both share the 2 cores), then scores both and the
# untrained model on held-out rooms. STEPS is what fits about an hour on the 2-core CPU.
set -euo pipefail
STEPS=${STEPS:-450}
OUT=${OUT:-/tmp/vggt3_demo}
python eval.py synthetic "$OUT/train" --scenes 32 --views 24 --size 70 --seed 100
python eval.py synthetic "$OUT/heldout" --scenes 6 --views 24 --size 70 --seed 900
# 8 views × 2 collections, every step a w/h ratio in [0.5, 2] at long side 70 (random crops)
common=(--config tiny --data "$OUT/train" --steps "$STEPS" --views 8 --batch 2 --lr 1e-3 --warmup 50
        --aspect 0.5:2 --save-every 50 --remat none --mesh none)
python train.py "${common[@]}" --workdir "$OUT/run_ttt" --export "$OUT/ttt" &
python train.py "${common[@]}" --workdir "$OUT/run_softmax" --mixer softmax --export "$OUT/softmax" &
wait
python -c "import vggt3_jax; vggt3_jax.build_model('tiny_ttt', seed=0).save('$OUT/untrained', overwrite=True)"
for m in ttt softmax untrained; do
  python eval.py run "$OUT"/heldout/* --checkpoint "$OUT/$m" --views 24 --output "$OUT/eval_$m"
done
