"""Writes a contact sheet of a trajectories part: one row per step, the views side by side
(RGB above depth). Usage: python3 tools/panorama_png.py PART.parquet OUT.png [EPISODE_INDEX]"""
import sys

import numpy as np
import pyarrow.parquet as pq
from PIL import Image

t = pq.read_table(sys.argv[1]).to_pydict()
episodes = sorted(set(t["episode_id"]))
ep = episodes[int(sys.argv[3]) if len(sys.argv) > 3 else 0]
rows = [i for i, e in enumerate(t["episode_id"]) if e == ep]
steps = sorted(set(t["step"][i] for i in rows))
views = sorted(set(t["view"][i] for i in rows))
w, h = t["width"][rows[0]], t["height"][rows[0]]
sheet = np.zeros((len(steps) * 2 * h, len(views) * w, 3), np.uint8)
for i in rows:
    s, v = steps.index(t["step"][i]), views.index(t["view"][i])
    rgb = np.array(t["rgb"][i], np.uint8).reshape(h, w, 3)
    d = np.array(t["depth"][i], np.float32).reshape(h, w)
    dv = (np.clip(d / 10.0, 0, 1) * 255).astype(np.uint8)
    sheet[2 * s * h:(2 * s + 1) * h, v * w:(v + 1) * w] = rgb
    sheet[(2 * s + 1) * h:(2 * s + 2) * h, v * w:(v + 1) * w] = dv[..., None]
Image.fromarray(sheet).save(sys.argv[2])
print(ep, len(steps), "steps")
