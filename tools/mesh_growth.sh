#!/usr/bin/env bash
# Mesh-world growth: simulate (+ project) on an exported house at max_steps 6 and 15.
set -euo pipefail
# Usage: tools/mesh_growth.sh [WORKDIR]   (after `make build`; needs python3 with pyarrow)
cd "$(dirname "$0")/.."
repo=$PWD
B=$repo/target/release/unitedvln
work=${1:-$repo/target/mesh-growth}
for steps in 6 15; do
  # the same planned episodes (max_steps 6), walked in $steps evenly spaced steps
  d=$work/s$steps; rm -rf $d; mkdir -p $d/scenes/sim
  sed -e 's/^scenes = 2/scenes = 1/' \
      -e 's/^stages = .*/stages = ["episodes", "simulate"]/' $repo/pipelines/default.toml > $d/sim.toml
  $B run $d/sim.toml --out $d/sim >/dev/null 2>&1
  $B export-scene $d/sim.toml --scene simhouse-7-000 --out $d/scenes/sim/house.glb 2>/dev/null
  python3 $repo/tools/r2r_from_episodes.py $d/sim/episodes/part-00000-of-00002.parquet sim/house.glb $d/ep0.json.gz $steps
  sed -e 's/^stages = .*/stages = ["episodes", "simulate", "project"]/' $d/sim.toml > $d/mesh.toml
  printf '\n[world]\nkind = "mesh"\nscenes_dir = "%s"\n\n[vlnce]\npath = "%s"\nsplits = ["val_unseen"]\n' $d/scenes $d/ep0.json.gz >> $d/mesh.toml
  sed -i 's/^shards = 2/shards = 1/' $d/mesh.toml
  $B episodes $d/mesh.toml --out $d/mesh >/dev/null 2>&1
  for st in simulate project; do
    echo "== $steps steps: $st"
    /usr/bin/time -f "wall %e s" $repo/tools/peak_rss_anon.sh $B $st $d/mesh.toml --out $d/mesh 2>&1 | grep -E "^wall|peak"
  done
  python3 - $d <<'PY'
import sys, json, os
d = sys.argv[1]
for ds in ["episodes", "trajectories", "point_cloud"]:
    m = json.load(open(f"{d}/mesh/{ds}/_manifest.json"))
    p = list(m["parts"].values())[0]
    print(ds, p["rows"], "rows", p["bytes"], "bytes", p["stats"])
PY
done
