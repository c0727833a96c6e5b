#!/bin/bash
# downtown sixth pass, stage 2: export (the radius chosen on the calibration days), then the test day
set -euo pipefail
cd /work/runs/dt
export OMP_NUM_THREADS=1 PYTHONPATH=/work/runs/wt2
PY=/work/main/.venv/bin/python
strm() { $PY -m strm_cli "$@"; }
date; echo "stage2 at $(git -C /work/runs/wt2 rev-parse --short HEAD)"
echo '{"map": {"min_gate_m": 3000.0}}' > global.json
D=downtown-big/drives
for S in 0 1; do
  strm export run-s$S/best.safetensors --name downtown --place place-s$S --map-descriptor place --map-refine \
      --no-tracker --serving global.json --dataset downtown-big/place64.h5 --out bundles/combo-s$S --map-held-out \
      --fit-drives drive_006 drive_020 drive_021 drive_022 drive_023 > export-s$S.log 2>&1 &
done
wait; date
strm evaluate bundles/combo-s0,bundles/combo-s1 $D/drive_007 --region downtown-big/region \
    --dataset downtown-big/place64.h5 --label "place map, global" --out test-combo > eval.log 2>&1
date; echo stage2 done
