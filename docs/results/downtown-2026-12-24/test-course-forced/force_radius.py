"""Ablation row, not used to choose: the served bundle with the best radius model of one family (by the
held-out RMS export recorded) forced, its scales fitted on the same calibration days as export's fit;
written as a copy of the bundle with only the radius fields changed.

    PYTHONPATH=. python force_radius.py {course|agreement} bundles/course-s0 bundles/courseforced-s0 downtown-big/place64.h5
"""

import json
import shutil
import sys
from pathlib import Path

import numpy as np

from strm.bundle.manifest import MapSettings
from strm.data.dataset import DriveDataset
from strm.evaluation.frames import encode_frames, frame_descriptors
from strm.export import map_builder as mb
from strm.runtime import Runtime
from strm.runtime.latent_map import LatentMap

family, src, out, dataset = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]), sys.argv[4]
prefix = {"course": mb.STEADY_PREFIX, "agreement": mb.AGREEMENT_PREFIX}[family]
man = json.loads((src / "manifest.json").read_text())
spec = man["latent_map"]
cal = spec["calibration"]
name = min((n for n in cal["held_out_rms"] if n.startswith(prefix)), key=cal["held_out_rms"].get)
print("forcing:", name, cal["held_out_rms"][name], flush=True)
rt = Runtime(src)
npz = np.load(src / spec["file"])
keys, mlat, mlon = npz["descriptors"], npz["lat"], npz["lon"]
params = MapSettings(**{k: v for k, v in spec.items() if k in MapSettings.model_fields})
runs, days = [], []
with DriveDataset(dataset) as data:
    for d, drive in enumerate(cal["drives"]):
        idx = data.indices_of_drive(drive)
        mu = encode_frames(rt, data, idx)
        q = frame_descriptors(rt, data, idx, "place", mu)
        track = mb.stream_head(rt, data, idx, mu, q)
        inside = np.isin(np.round(mlat, 9) + 1j * np.round(mlon, 9),
                         np.round(data.lat[idx], 9) + 1j * np.round(data.lon[idx], 9))
        print(drive, len(idx), "frames;", int(inside.sum()), "of them in the map (left out of its fold)", flush=True)
        runs.append(mb.refine_track(track, LatentMap(keys[~inside], mlat[~inside], mlon[~inside], params)))
        days.append(np.full(len(idx), d))
errors, radii, sims, jumps, wobble = (np.concatenate([r[j] for r in runs]) for j in range(5))
day = np.concatenate(days)
fit = mb.fit_radius_scales(errors, radii, sims, day, jumps, wobble)
print("export's rule keeps:", fit.model, {k: round(v, 3) for k, v in fit.held_out_coverage.items()}, flush=True)
if fit.held_out_rms:
    print("held-out shares of the forced model:", name, round(fit.held_out_rms[name], 4), flush=True)
found = np.isfinite(sims)
ratio = (errors / np.maximum(radii, 1e-6))[found]
reads = mb.StreamReads(jumps[found], np.sqrt(np.maximum(radii[found] ** 2 - mb.RADIUS_FLOOR_M ** 2, 0.0)), wobble[found])
scales = mb.radius_models(sims[found], jumps[found], wobble[found])[name](ratio, sims[found], reads)
print("forced scales:", scales, flush=True)
if out.exists():
    shutil.rmtree(out)
shutil.copytree(src, out)
for field in mb.RADIUS_FIELDS:
    spec.pop(field, None)
spec.update({k: v for k, v in scales.items() if v is not None})
spec["calibration"] = {**cal, "radius_model": name + " (forced for an ablation row)"}
(out / "manifest.json").write_text(json.dumps(man, indent=2))
print("wrote", out)
