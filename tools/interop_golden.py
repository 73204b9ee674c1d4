"""Fixtures for reading other tools' files (tests/interop.rs).

- point_cloud_<codec>.parquet: one `point_cloud` part written by pyarrow with each codec it
  offers by default or commonly (snappy is pyarrow's default), same rows in each.
- rgba.png, la.png: images with transparency; *_clip_rgb.bin are the RGB bytes that
  transformers' CLIPImageProcessor works on (its convert_to_rgb: alpha_composite onto white).
- photo.jpg (4:2:0) and photo444.jpg: JPEGs; *_pil_rgb.bin are Pillow's decoded RGB bytes.

Needs pyarrow, Pillow and numpy; CI uses the committed outputs.
"""
import os
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

out = sys.argv[1] if len(sys.argv) > 1 else "tests/fixtures/interop"
os.makedirs(out, exist_ok=True)
rng = np.random.default_rng(5)

n = 300
schema = pa.schema(
    [
        pa.field("episode_id", pa.string(), nullable=False),
        pa.field("step", pa.uint32(), nullable=False),
        pa.field("view", pa.uint32(), nullable=False),
        pa.field("x", pa.float32(), nullable=False),
        pa.field("y", pa.float32(), nullable=False),
        pa.field("z", pa.float32(), nullable=False),
        pa.field("r", pa.uint8(), nullable=False),
        pa.field("g", pa.uint8(), nullable=False),
        pa.field("b", pa.uint8(), nullable=False),
    ]
)
i = np.arange(n)
table = pa.table(
    {
        "episode_id": ["ep-a" if k < 200 else "ep-b" for k in i],
        "step": (i // 50).astype(np.uint32),
        "view": (i % 12).astype(np.uint32),
        "x": (i * 0.25).astype(np.float32),
        "y": np.full(n, 1.5, np.float32),
        "z": (-(i.astype(np.float32)) / 7).astype(np.float32),
        "r": (i % 256).astype(np.uint8),
        "g": ((i * 7) % 256).astype(np.uint8),
        "b": ((i * 13) % 256).astype(np.uint8),
    },
    schema=schema,
)
pq.write_table(table, f"{out}/point_cloud_default.parquet")  # pyarrow's default: snappy
for codec in ["snappy", "gzip", "lz4", "zstd", "none"]:
    pq.write_table(table, f"{out}/point_cloud_{codec}.parquet", compression=codec)


def convert_to_rgb(image):
    # transformers.image_transforms.convert_to_rgb, as CLIPImageProcessor calls it.
    if image.mode == "RGB":
        return image
    image_rgba = image.convert("RGBA")
    background = Image.new("RGBA", image_rgba.size, (255, 255, 255))
    return Image.alpha_composite(background, image_rgba).convert("RGB")


h, w = 29, 37
rgba = rng.integers(0, 256, (h, w, 4), dtype=np.uint8)
rgba[0, :, 3] = 0
rgba[1, :, 3] = 255
rgba[2, :, 3] = np.arange(w, dtype=np.uint8) * 7
img = Image.fromarray(rgba, "RGBA")
img.save(f"{out}/rgba.png")
np.asarray(convert_to_rgb(Image.open(f"{out}/rgba.png"))).tofile(f"{out}/rgba_clip_rgb.bin")
la = Image.fromarray(rgba[:, :, [0, 3]], "LA")
la.save(f"{out}/la.png")
np.asarray(convert_to_rgb(Image.open(f"{out}/la.png"))).tofile(f"{out}/la_clip_rgb.bin")

# A photo-like JPEG: smooth gradients, edges and noise, odd size (partial MCUs).
yy, xx = np.mgrid[0:45, 0:61]
photo = np.stack([xx * 4, yy * 5, (xx + yy) * 2], -1).astype(np.float64)
photo[10:30, 20:40] = [200, 40, 90]
photo += rng.normal(0, 12, photo.shape)
photo = np.clip(photo, 0, 255).astype(np.uint8)
Image.fromarray(photo, "RGB").save(f"{out}/photo.jpg", quality=90)  # Pillow's default 4:2:0
Image.fromarray(photo, "RGB").save(f"{out}/photo444.jpg", quality=95, subsampling=0)
for name in ["photo", "photo444"]:
    dec = Image.open(f"{out}/{name}.jpg")
    assert dec.mode == "RGB"
    np.asarray(dec).tofile(f"{out}/{name}_pil_rgb.bin")
print("wrote", out)
