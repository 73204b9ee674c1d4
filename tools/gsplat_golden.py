"""Golden outputs for the splatting renderer from gsplat 1.5.3's own math.

Projection: gsplat's pure-torch `_world_to_cam` and `_persp_proj` (the Jacobian clamp),
then the eps2d blur, conic and opacity-aware radius exactly as in
csrc/ProjectionEWA3DGSFused.cu. Tile intersection: a port of csrc/IntersectTile.cu.
Compositing: a line-by-line port of csrc/RasterizeToPixels3DGSFwd.cu (its CUDA kernel does
not run on a CPU), vectorised over the pixels of a tile. Everything in float32.

    pip install torch gsplat==1.5.3 numpy
    python3 tools/gsplat_golden.py tests/fixtures/gsplat

Each case is CASE.json (shapes, settings, cameras) + CASE.bin (little-endian float32
arrays, in the order listed under "arrays").
"""
import json
import math
import os
import sys

import numpy as np
import torch
from gsplat.cuda._torch_impl import _persp_proj, _quat_scale_to_covar_preci, _world_to_cam

ALPHA_THRESHOLD = np.float32(1.0 / 255.0)
TILE = 16


def project(means, quats, scales, opacities, viewmats, Ks, width, height, eps2d=0.3, near=0.01, far=1e10):
    covars, _ = _quat_scale_to_covar_preci(torch.from_numpy(quats), torch.from_numpy(scales), compute_preci=False)
    means_c, covars_c = _world_to_cam(torch.from_numpy(means), covars, torch.from_numpy(viewmats))
    means2d, cov2d = _persp_proj(means_c, covars_c, torch.from_numpy(Ks), width, height)
    means_c, means2d, cov2d = means_c.numpy(), means2d.numpy(), cov2d.numpy().copy()
    C, N = means2d.shape[:2]
    cov2d[..., 0, 0] += np.float32(eps2d)
    cov2d[..., 1, 1] += np.float32(eps2d)
    det = cov2d[..., 0, 0] * cov2d[..., 1, 1] - cov2d[..., 0, 1] * cov2d[..., 1, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        conics = np.stack([cov2d[..., 1, 1] / det, -cov2d[..., 0, 1] / det, cov2d[..., 0, 0] / det], -1).astype(np.float32)
    depths = means_c[..., 2]
    op = np.broadcast_to(opacities[None, :], (C, N))
    with np.errstate(divide="ignore", invalid="ignore"):
        extend = np.minimum(np.float32(3.33), np.sqrt(np.float32(2.0) * np.log(op / ALPHA_THRESHOLD))).astype(np.float32)
        rx = np.ceil(extend * np.sqrt(cov2d[..., 0, 0]))
        ry = np.ceil(extend * np.sqrt(cov2d[..., 1, 1]))
    valid = (depths >= near) & (depths <= far) & (det > 0) & (op >= ALPHA_THRESHOLD)
    valid &= ~((rx <= 0) & (ry <= 0))
    valid &= ~((means2d[..., 0] + rx <= 0) | (means2d[..., 0] - rx >= width) | (means2d[..., 1] + ry <= 0) | (means2d[..., 1] - ry >= height))
    radii = np.where(valid[..., None], np.stack([rx, ry], -1), 0).astype(np.int32)
    return means2d.astype(np.float32), conics, depths.astype(np.float32), radii


def isect_tiles(means2d, radii, depths, width, height):
    """Per camera: (tile, depth, gaussian) sorted; ties by Gaussian index (stable)."""
    tw, th = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    out = []
    for c in range(means2d.shape[0]):
        tiles, ds, ids = [], [], []
        for g in range(means2d.shape[1]):
            rx, ry = radii[c, g]
            if rx <= 0 or ry <= 0:
                continue
            tx, ty = means2d[c, g, 0] / np.float32(TILE), means2d[c, g, 1] / np.float32(TILE)
            trx, try_ = np.float32(rx) / np.float32(TILE), np.float32(ry) / np.float32(TILE)
            clamp = lambda v, hi: min(max(0, int(v)) if v > 0 else 0, hi)
            x0, y0 = clamp(math.floor(tx - trx), tw), clamp(math.floor(ty - try_), th)
            x1, y1 = clamp(math.ceil(tx + trx), tw), clamp(math.ceil(ty + try_), th)
            for y in range(y0, y1):
                for x in range(x0, x1):
                    tiles.append(y * tw + x)
                    ds.append(depths[c, g].view(np.int32))
                    ids.append(g)
        tiles, ds, ids = np.array(tiles, np.int64), np.array(ds, np.int64), np.array(ids, np.int64)
        order = np.lexsort((ids, ds, tiles))
        out.append((tiles[order], ids[order]))
    return out


def rasterize(means2d, conics, depths, opacities, colors, isects, width, height, bg, alpha_max):
    C, _ = means2d.shape[:2]
    ch = colors.shape[-1]
    tw, th = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    out_c = np.zeros((C, height, width, ch), np.float32)
    out_a = np.zeros((C, height, width), np.float32)
    out_d = np.zeros((C, height, width), np.float32)
    for c in range(C):
        tiles, ids = isects[c]
        for t in range(tw * th):
            tx, ty = t % tw, t // tw
            jj, ii = np.meshgrid(np.arange(tx * TILE, tx * TILE + TILE), np.arange(ty * TILE, ty * TILE + TILE))
            jj, ii = jj.ravel(), ii.ravel()
            px, py = jj.astype(np.float32) + np.float32(0.5), ii.astype(np.float32) + np.float32(0.5)
            T = np.ones(TILE * TILE, np.float32)
            done = ~((ii < height) & (jj < width))
            pix = np.zeros((TILE * TILE, ch), np.float32)
            dep = np.zeros(TILE * TILE, np.float32)
            for g in ids[tiles == t]:
                conic, xy, opac = conics[c, g], means2d[c, g], opacities[g]
                dx, dy = xy[0] - px, xy[1] - py
                sigma = np.float32(0.5) * (conic[0] * dx * dx + conic[2] * dy * dy) + conic[1] * dx * dy
                alpha = np.minimum(np.float32(alpha_max), opac * np.exp(-sigma)).astype(np.float32)
                skip = (sigma < 0) | (alpha < ALPHA_THRESHOLD) | done
                next_T = (T * (np.float32(1.0) - alpha)).astype(np.float32)
                stop = (~skip) & (next_T <= np.float32(1e-4))
                done = done | stop
                use = (~skip) & (~stop)
                vis = (alpha * T).astype(np.float32)
                pix[use] += colors[g][None, :] * vis[use][:, None]
                dep[use] += depths[c, g] * vis[use]
                T = np.where(use, next_T, T)
            ok = (ii < height) & (jj < width)
            out_a[c, ii[ok], jj[ok]] = np.float32(1.0) - T[ok]
            out_c[c, ii[ok], jj[ok]] = pix[ok] + T[ok][:, None] * bg[None, :]
            a = np.float32(1.0) - T[ok]
            out_d[c, ii[ok], jj[ok]] = np.where(T[ok] < 1, dep[ok] / np.where(a > 0, a, 1), 0)
    return out_c, out_a, out_d


def habitat_viewmat(position, heading):
    """World-to-camera (OpenCV) of a level camera at a Habitat heading."""
    c, s = math.cos(heading), math.sin(heading)
    ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    r_c2w = ry @ np.diag([1.0, -1.0, -1.0])
    r = r_c2w.T
    t = -r @ np.asarray(position, np.float64)
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m.astype(np.float32)


def write_case(outdir, name, means, quats, scales, opacities, colors, viewmats, width, height, fx, fy, cx, cy, bg, alpha_max=0.999):
    C = viewmats.shape[0]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float32)
    Ks = np.broadcast_to(K, (C, 3, 3)).copy()
    m2d, con, dep, radii = project(means, quats, scales, opacities, viewmats, Ks, width, height)
    isects = isect_tiles(m2d, radii, dep, width, height)
    oc, oa, od = rasterize(m2d, con, dep, opacities, colors, isects, width, height, bg, alpha_max)
    arrays = {
        "means": means, "quats": quats, "scales": scales, "opacities": opacities, "colors": colors,
        "viewmats": viewmats, "background": bg,
        "radii": radii.astype(np.float32), "means2d": m2d, "depths": dep,
        "render_colors": oc, "render_alphas": oa, "render_depths": od,
    }
    meta = {"name": name, "n": int(means.shape[0]), "cameras": C, "channels": int(colors.shape[1]), "width": width, "height": height,
            "fx": fx, "fy": fy, "cx": cx, "cy": cy, "alpha_max": alpha_max, "arrays": []}
    with open(os.path.join(outdir, name + ".bin"), "wb") as f:
        for k, a in arrays.items():
            a = np.ascontiguousarray(a, dtype="<f4")
            meta["arrays"].append({"name": k, "shape": list(a.shape), "count": int(a.size)})
            f.write(a.tobytes())
    with open(os.path.join(outdir, name + ".json"), "w") as f:
        json.dump(meta, f, indent=1)
    print(name, "visible:", int((radii[..., 0] > 0).sum()), "alpha mean:", float(oa.mean()))


def main():
    outdir = sys.argv[1]
    os.makedirs(outdir, exist_ok=True)
    rng = np.random.default_rng(0)
    f32 = lambda a: np.asarray(a, np.float32)
    ident = np.array([[1, 0, 0, 0]], np.float32)
    cam0 = np.eye(4, dtype=np.float32)[None]

    # One Gaussian straight ahead, slightly anisotropic and rotated.
    q = f32([[0.9, 0.1, -0.2, 0.3]])
    write_case(outdir, "one", f32([[0.1, -0.05, 2.0]]), q, f32([[0.2, 0.1, 0.15]]), f32([0.8]), f32([[0.9, 0.4, 0.1]]),
               cam0, 32, 32, 30.0, 30.0, 16.0, 16.0, f32([0.0, 0.0, 0.0]))

    # Overlapping Gaussians at exactly equal depth (order decided by index), and the 0.99 clamp.
    n = 6
    means = np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n), np.full(n, 1.5)], 1)
    write_case(outdir, "equal_depth", f32(means), np.repeat(ident, n, 0), f32(np.full((n, 3), 0.25)), f32(np.full(n, 0.95)),
               f32(rng.uniform(0, 1, (n, 3))), cam0, 48, 40, 40.0, 40.0, 24.0, 20.0, f32([0.1, 0.2, 0.3]), alpha_max=0.99)

    # Behind the camera, in front of but too close to the near plane, straddling it, and
    # crossing the image edge.
    means = f32([[0, 0, -1.0], [0.0, 0.0, 0.005], [0.02, 0.01, 0.03], [0.0, 0.05, 0.6], [1.2, 0.0, 1.0], [-0.5, 0.6, 1.1]])
    n = len(means)
    write_case(outdir, "near_plane", means, np.repeat(ident, n, 0), f32([[0.5] * 3, [0.3] * 3, [0.2] * 3, [0.1, 0.3, 0.05], [0.4] * 3, [0.2] * 3]),
               f32([0.9, 0.9, 0.7, 0.6, 0.9, 0.5]), f32(rng.uniform(0, 1, (n, 3))), cam0, 32, 32, 28.0, 28.0, 16.0, 16.0, f32([0, 0, 0]))

    # 2,000 random Gaussians around a 12-view panorama (Habitat camera rig), non-square
    # images with partial tiles.
    n = 2000
    r = rng.uniform(0.8, 5.0, n)
    a = rng.uniform(0, 2 * math.pi, n)
    means = np.stack([r * np.cos(a), rng.uniform(0.0, 2.5, n), r * np.sin(a)], 1)
    quats = rng.normal(size=(n, 4))
    scales = np.exp(rng.uniform(np.log(0.02), np.log(0.4), (n, 3)))
    opac = rng.uniform(0.0, 1.0, n)
    views = np.stack([habitat_viewmat([0.2, 1.25, -0.1], 0.4 - i * math.pi / 6) for i in range(12)])
    write_case(outdir, "random_2000", f32(means), f32(quats), f32(scales), f32(opac), f32(rng.uniform(0, 1, (n, 3))),
               views, 40, 24, 20.0, 20.0, 20.0, 12.0, f32([0.0, 0.0, 0.0]))

    # 32 channels (feature Gaussians), background set.
    n = 300
    means = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(0.5, 4, n)], 1)
    write_case(outdir, "features_32", f32(means), f32(rng.normal(size=(n, 4))), f32(np.exp(rng.uniform(np.log(0.03), np.log(0.3), (n, 3)))),
               f32(rng.uniform(0.05, 1, n)), f32(rng.normal(size=(n, 32))), np.stack([cam0[0], habitat_viewmat([0, 0, 0.3], 3.0)]),
               32, 32, 24.0, 24.0, 16.0, 16.0, f32(rng.normal(size=32) * 0.1))


if __name__ == "__main__":
    main()
