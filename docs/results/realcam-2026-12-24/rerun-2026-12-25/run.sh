#!/usr/bin/env bash
# Autzen real-orthophoto rerun (issue 30's commands, docs/results/realcam-2026-12-24/README.md), at the current head.
set -euo pipefail
export OMP_NUM_THREADS=1
WT=/work/runs/autzen/wt
PY=/work/main/.venv/bin/python
export PYTHONPATH=$WT
cd /work/runs/autzen
S="$PY -m strm_cli"
ORTHO=/work/shared/orthophotos/autzen.tif
C=44.0583,-123.0685
stamp(){ echo "== $(date -u +%H:%M:%S) $*"; }
if [ ! -f autzen-real/world.json ]; then
  stamp simulate
  $S simulate autzen-real-a --ortho $ORTHO --centre $C --drives 4 --seed 0 --fps 2 --real-flight --quiet --credit "PDAL contributors, PDAL/data (CC BY 4.0)" &
  $S simulate autzen-real-b --ortho $ORTHO --centre $C --drives 4 --first-drive 4 --seed 0 --fps 2 --real-flight --quiet --credit "PDAL contributors, PDAL/data (CC BY 4.0)" &
  wait
  mv autzen-real-a autzen-real
  for d in autzen-real-b/drives/*; do mv "$d" autzen-real/drives/; done
fi
stamp dataset
[ -f autzen-real/train64.h5 ] || $S dataset build autzen-real/region autzen-real/drives/drive_00[0-6] --out autzen-real/train64.h5 --fpp-size 64 --gmp-size 64 --quiet
stamp train
for s in 0 1; do
  [ -f autzen-real/runs/sliding-s$s/best.safetensors ] || $S train autzen-real/train64.h5 --preset medium --arch transformer --seed $s --epochs 200 --max-minutes 25 --test-drives drive_006 --out autzen-real/runs/sliding-s$s > train-s$s.log 2>&1 &
done
wait
stamp export
for s in 0 1; do
  [ -f autzen-real/bundles/sliding-s$s/manifest.json ] || $S export autzen-real/runs/sliding-s$s/best.safetensors --out autzen-real/bundles/sliding-s$s --name autzen > export-s$s.log 2>&1 &
done
wait
stamp evaluate
$S evaluate autzen-real/bundles/sliding-s0,autzen-real/bundles/sliding-s1 autzen-real/drives/drive_007 --region autzen-real/region --dataset autzen-real/train64.h5 --label "STRM + map + tracker" --out autzen-real/report-007 > evaluate.log 2>&1
stamp robustness
B=autzen-real/bundles/sliding-s0,autzen-real/bundles/sliding-s1
$PY $WT/bench/robustness.py --ortho $ORTHO --centre $C --bundles $B --out robust-a --duration-s 600 --factors none,terrain,altitude,lens,mount > robust-a.log 2>&1 &
$PY $WT/bench/robustness.py --ortho $ORTHO --centre $C --bundles $B --out robust-b --duration-s 600 --factors gimbal,speed,map,all > robust-b.log 2>&1 &
wait
stamp done
