#!/bin/bash
# downtown seventh pass, stage 2: export (the radius fitted and chosen on the nine calibration days), then
# the test day, with the sixth pass's commands otherwise.
set -euo pipefail
cd /work/runs/dt
export OMP_NUM_THREADS=1 PYTHONPATH=/work/runs/wt
PY=/work/main/.venv/bin/python
strm() { $PY -m strm_cli "$@"; }
date; echo "stage2 at $(git -C /work/runs/wt rev-parse --short HEAD)"
echo '{"map": {"min_gate_m": 3000.0}}' > global.json
D=downtown-big/drives
VAL="drive_006 $(printf "drive_%03d " $(seq 16 23))"
for S in 0 1; do
  strm export run-s$S/best.safetensors --name downtown --place place-s$S --map-descriptor place --map-refine \
      --no-tracker --serving global.json --dataset downtown-big/place64.h5 --out bundles/nine-s$S --map-held-out \
      --fit-drives $VAL > export-s$S.log 2>&1 &
done
wait; date
strm evaluate bundles/nine-s0,bundles/nine-s1 $D/drive_007 --region downtown-big/region \
    --dataset downtown-big/place64.h5 --label "place map, global" --out test-nine > eval.log 2>&1
date; echo stage2 done
