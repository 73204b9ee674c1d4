"""PSNR and SSIM of a fixed noisy image pair, computed with the 3DGS code's formulas in
PyTorch (gaussian window 11, sigma 1.5, conv2d zero padding 5), for tests/metrics.rs.

    python3 tools/metrics_golden.py tests/fixtures/metrics
"""
import json
import math
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F


def gaussian(window_size, sigma):
    gauss = torch.Tensor([math.exp(-(x - window_size // 2) ** 2 / float(2 * sigma ** 2)) for x in range(window_size)])
    return gauss / gauss.sum()


def create_window(window_size, channel):
    _1D_window = gaussian(window_size, 1.5).unsqueeze(1)
    _2D_window = _1D_window.mm(_1D_window.t()).float().unsqueeze(0).unsqueeze(0)
    return _2D_window.expand(channel, 1, window_size, window_size).contiguous()


def ssim(img1, img2, window_size=11):
    channel = img1.size(-3)
    window = create_window(window_size, channel).type_as(img1)
    mu1 = F.conv2d(img1, window, padding=window_size // 2, groups=channel)
    mu2 = F.conv2d(img2, window, padding=window_size // 2, groups=channel)
    mu1_sq, mu2_sq, mu1_mu2 = mu1.pow(2), mu2.pow(2), mu1 * mu2
    sigma1_sq = F.conv2d(img1 * img1, window, padding=window_size // 2, groups=channel) - mu1_sq
    sigma2_sq = F.conv2d(img2 * img2, window, padding=window_size // 2, groups=channel) - mu2_sq
    sigma12 = F.conv2d(img1 * img2, window, padding=window_size // 2, groups=channel) - mu1_mu2
    C1, C2 = 0.01 ** 2, 0.03 ** 2
    ssim_map = ((2 * mu1_mu2 + C1) * (2 * sigma12 + C2)) / ((mu1_sq + mu2_sq + C1) * (sigma1_sq + sigma2_sq + C2))
    return ssim_map.mean()


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    rng = np.random.default_rng(3)
    h, w = 40, 56
    yy, xx = np.mgrid[0:h, 0:w]
    a = np.stack([0.5 + 0.4 * np.sin(xx / 5.0 + c) * np.cos(yy / 7.0) for c in range(3)], -1)
    b = np.clip(a + rng.normal(0, 0.08, a.shape) + 0.05 * (xx[..., None] > 30), 0, 1)
    a, b = a.astype(np.float32), b.astype(np.float32)
    ta = torch.from_numpy(a).permute(2, 0, 1)[None].double()
    tb = torch.from_numpy(b).permute(2, 0, 1)[None].double()
    mse = float(((ta - tb) ** 2).mean())
    res = {"width": w, "height": h, "channels": 3, "psnr": 10 * math.log10(1 / mse), "ssim": float(ssim(ta, tb)),
           "l1": float((ta - tb).abs().mean()), "torch": torch.__version__}
    with open(os.path.join(out, "pair.json"), "w") as f:
        json.dump(res, f, indent=1)
    with open(os.path.join(out, "pair.bin"), "wb") as f:
        f.write(a.astype("<f4").tobytes())
        f.write(b.astype("<f4").tobytes())
    print(res)


if __name__ == "__main__":
    main()
