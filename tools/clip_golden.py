"""Parity fixtures for the CLIP vision encoder (tests/clip.rs) from Hugging Face transformers.

1. A tiny random CLIPVisionModelWithProjection (hidden 64, 2 layers, 4 heads, patch 16,
   image 224, projection 32, quick-GELU) with every tensor perturbed, so zero biases and
   unit gains cannot hide a porting bug: model.safetensors and its outputs
   (last_hidden_state, pooler_output, image_embeds) on a fixed input batch that the test
   recomputes from the same formula (so the batch itself is not stored).
2. CLIPImageProcessor (the openai/clip-vit-base-patch16 settings: shortest edge 224,
   bicubic, centre crop 224, rescale, normalise) on three procedural images of different
   sizes and aspect ratios; every 4th pixel of pixel_values is stored.

    pip install torch transformers safetensors numpy pillow
    python3 tools/clip_golden.py tests/fixtures/clip
"""
import json
import math
import os
import sys

import numpy as np
import torch
from safetensors.torch import save_file
from transformers import CLIPImageProcessor, CLIPVisionConfig, CLIPVisionModelWithProjection


def input_batch(n=2, size=224):
    n_, c_, i_, j_ = np.meshgrid(np.arange(n), np.arange(3), np.arange(size), np.arange(size), indexing="ij")
    x = 1.5 * np.sin(0.1 * i_ + 0.07 * j_ + c_ + 0.5 * n_) + 0.3 * np.cos(0.013 * i_ * j_ / 7.0 + c_)
    return x.astype(np.float32)


def image(w, h, k):
    i, j, c = np.meshgrid(np.arange(h), np.arange(w), np.arange(3), indexing="ij")
    return ((i * 7 + j * 13 + c * 50 + (i * j + k) % 17 + 40 * ((i // 9 + j // 11) % 2)) % 256).astype(np.uint8)


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(0)
    cfg = CLIPVisionConfig(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                           patch_size=16, image_size=224, projection_dim=32, hidden_act="quick_gelu", layer_norm_eps=1e-5)
    model = CLIPVisionModelWithProjection(cfg).eval()
    with torch.no_grad():
        for _, p in model.named_parameters():
            p.add_(0.05 * torch.randn_like(p))
    state = {k: v.contiguous() for k, v in model.state_dict().items() if "position_ids" not in k}
    save_file(state, os.path.join(out, "model.safetensors"))
    x = torch.from_numpy(input_batch())
    with torch.no_grad():
        o = model(pixel_values=x)
        pooled = model.vision_model(pixel_values=x).pooler_output
    arrays = {"last_hidden_state": o.last_hidden_state, "pooler_output": pooled, "image_embeds": o.image_embeds}
    meta = {"config": {"hidden": 64, "intermediate": 128, "layers": 2, "heads": 4, "patch": 16, "image": 224, "projection": 32},
            "transformers": __import__("transformers").__version__, "torch": torch.__version__, "arrays": []}
    with open(os.path.join(out, "outputs.bin"), "wb") as f:
        for k, a in arrays.items():
            a = a.detach().numpy().astype("<f4")
            meta["arrays"].append({"name": k, "shape": list(a.shape)})
            f.write(a.tobytes())

    proc = CLIPImageProcessor()  # defaults = openai/clip-vit-base-patch16's preprocessor_config
    sizes = [(96, 64), (50, 120), (260, 240)]
    meta["images"] = []
    with open(os.path.join(out, "preprocess.bin"), "wb") as f:
        for k, (w, h) in enumerate(sizes):
            pv = proc(images=image(w, h, k), return_tensors="np")["pixel_values"][0]
            sub = np.ascontiguousarray(pv[:, ::4, ::4]).astype("<f4")
            meta["images"].append({"width": w, "height": h, "seed": k, "shape": list(sub.shape)})
            f.write(sub.tobytes())
    meta["processor"] = {"size": dict(proc.size), "crop_size": dict(proc.crop_size), "resample": int(proc.resample),
                         "image_mean": proc.image_mean, "image_std": proc.image_std}
    with open(os.path.join(out, "meta.json"), "w") as f:
        json.dump(meta, f, indent=1)
    print(json.dumps(meta["processor"]))


if __name__ == "__main__":
    main()
