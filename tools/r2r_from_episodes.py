# Writes an R2R-CE-format episode file from a simulator `episodes` part, each reference path
# resampled to N evenly spaced points, for running the mesh path on an exported house.
# Usage: python3 tools/r2r_from_episodes.py PART SCENE_ID OUT.json.gz N   (needs pyarrow)
import gzip, json, math, sys
import pyarrow.parquet as pq
part, scene_id, out, n = sys.argv[1:5]
n = int(n)

def resample(path, n):
    # n points evenly spaced along the polyline (the bench's 15-step walk).
    seg = [math.dist(a, b) for a, b in zip(path, path[1:])]
    total = sum(seg)
    out = []
    for k in range(n):
        s = total * k / (n - 1)
        i = 0
        while i < len(seg) - 1 and s > seg[i]:
            s -= seg[i]; i += 1
        f = 0 if seg[i] == 0 else min(s / seg[i], 1.0)
        out.append([a + f * (b - a) for a, b in zip(path[i], path[i + 1])])
    return out

eps = []
for k, r in enumerate(pq.read_table(part).to_pylist()):
    r["reference_path"] = resample(r["reference_path"], n)
    h = r["start_heading"]
    eps.append({"episode_id": k, "trajectory_id": k, "scene_id": scene_id,
                "start_position": r["reference_path"][0],
                "start_rotation": [0.0, math.sin(h / 2), 0.0, math.cos(h / 2)],
                "info": {"geodesic_distance": r["geodesic_distance"]},
                "goals": [{"position": r["reference_path"][-1], "radius": 3.0}],
                "instruction": {"instruction_text": r["instruction"], "instruction_tokens": []},
                "reference_path": r["reference_path"]})
with gzip.open(out, "wt") as f:
    json.dump({"episodes": eps, "instruction_vocab": {}}, f)
print(len(eps), "episodes,", sum(len(e["reference_path"]) for e in eps), "steps")
