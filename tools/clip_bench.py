"""PyTorch CPU time of CLIP ViT-B/16's vision tower (random weights) on 12 views at 224²,
with 1 and 2 threads: the baseline for benches/clip.rs.  python3 tools/clip_bench.py"""
import time

import torch
from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

cfg = CLIPVisionConfig(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                       patch_size=16, image_size=224, projection_dim=512, hidden_act="quick_gelu")
model = CLIPVisionModelWithProjection(cfg).eval()
x = torch.randn(12, 3, 224, 224)
for threads in (1, 2):
    torch.set_num_threads(threads)
    times = []
    with torch.no_grad():
        for _ in range(3):
            t = time.perf_counter()
            model(pixel_values=x)
            times.append(time.perf_counter() - t)
    m = sorted(times)[1]
    print(f"torch {torch.__version__} ViT-B/16, 12 views, {threads} thread(s): median {m:.3f} s = {12 / m:.2f} images/s")
