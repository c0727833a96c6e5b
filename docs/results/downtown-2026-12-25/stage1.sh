#!/bin/bash
# downtown seventh pass, stage 1: the world, the datasets, four trainings (two at a time, one per core).
# As the sixth pass, except that the place descriptors hold out nine days instead of five (drive_006 and
# drives 016-023): those are the days the radius is fitted and chosen on in stage 2.
set -euo pipefail
cd /work/runs/dt
export OMP_NUM_THREADS=1 PYTHONPATH=/work/runs/wt
PY=/work/main/.venv/bin/python
strm() { $PY -m strm_cli "$@"; }
date; echo "stage1 at $(git -C /work/runs/wt rev-parse --short HEAD)"
strm simulate downtown-big --preset downtown --drives 24 --seed 7 --fps 2 --another-map --workers 2 --quiet > sim.log 2>&1
date; tail -1 sim.log
D=downtown-big/drives
TRAIN="$D/drive_00[0-6] $(printf "$D/drive_%03d " $(seq 8 19))"
strm dataset build downtown-big/region $D/drive_00[0-6] --out downtown-big/train64.h5 --fpp-size 64 --gmp-size 64 --quiet > ds-train.log 2>&1 &
strm dataset build downtown-big/region $TRAIN $D/drive_02[0-3] --out downtown-big/place64.h5 --fpp-size 64 --gmp-size 64 --quiet > ds-place.log 2>&1 &
wait; date
for S in 0 1; do
  strm train downtown-big/train64.h5 --preset medium --arch transformer --seed $S --epochs 200 --max-minutes 20 \
      --test-drives drive_006 --out run-s$S > train-s$S.log 2>&1 &
done
wait; date
VAL="drive_006 $(printf "drive_%03d " $(seq 16 23))"
for S in 0 1; do
  strm place train downtown-big/place64.h5 --out place-s$S --seed $S --max-minutes 18 --val-drives $VAL > place-s$S.log 2>&1 &
done
wait; date; echo stage1 done
