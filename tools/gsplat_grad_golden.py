"""Golden GRADIENTS for the splatting renderer's backward pass, from PyTorch autograd.

The forward is the one of tools/gsplat_golden.py (gsplat 1.5.3 semantics), written as a
differentiable torch program:
  projection through gsplat's pure-torch `_quat_scale_to_covar_preci`, `_world_to_cam` and
  `_persp_proj` (so the Jacobian clamp of tx/ty is gsplat's own), + eps2d on the diagonal,
  conic = inverse of the blurred 2x2 written out, depth = camera-space z;
  radii and tile intersections are discrete and come, detached, from gsplat_golden.py;
  compositing per camera, per 16x16 tile, over the tile's Gaussians in (depth, index)
  order, vectorised over the tile's 256 pixels, with the rules of
  RasterizeToPixels3DGSFwd.cu (alpha = min(alpha_max, opac exp(-sigma)), skip where
  sigma < 0 or alpha < 1/255, stop before compositing where T (1 - alpha) <= 1e-4).
Outputs: colours = sum c alpha T + T_final bg; alphas = 1 - T_final;
depths = sum z alpha T / (1 - T_final) where T_final < 1, else 0 (expected depth).

Loss = sum(colours * Wc) + sum(alphas * Wa) + sum(depths * Wd) over all cameras, with fixed
standard-normal weights (Wd scaled by 0.1). Its gradients with respect to means, quats
(w, x, y, z, NOT pre-normalised: the gradient goes through gsplat's normalisation), scales,
opacities and colours are computed in float32 and, with the same radii and
intersections, once more in float64 (stored as float32 under *_f64 names).

`near_threshold` (N) is 1 for a Gaussian that, at some pixel the forward evaluated it at,
has alpha within 1e-4 relative of 1/255, opac exp(-sigma) within 1e-4 relative of
alpha_max, next_T within 1e-4 relative of 1e-4, or, in a camera that sees it, |x/z| or
|y/z| within 1e-4 relative of its Jacobian-clamp limit: there its gradient is not well
defined (a tiny change flips a discrete decision).

Min/clamp at a tie: alpha = opac exp(-sigma) where opac exp(-sigma) <= alpha_max, else the
constant alpha_max, so at a tie the full gradient flows (gsplat's backward kernel tests
`opac * vis <= MAX_ALPHA`; torch.minimum would split it in half).

    pip install torch gsplat==1.5.3 numpy   (gsplat with --no-deps: only its torch code is used)
    python3 tools/gsplat_grad_golden.py tests/fixtures/gsplat_grad

Each case is CASE.json (shapes, settings, cameras) + CASE.bin (little-endian float32
arrays, in the order listed under "arrays"), as for tools/gsplat_golden.py.
"""
import json
import math
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F
from gsplat.cuda._torch_impl import _persp_proj, _quat_scale_to_covar_preci, _world_to_cam

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gsplat_golden  # noqa: E402

TILE = gsplat_golden.TILE
ALPHA_THRESHOLD = float(np.float32(1.0 / 255.0))
T_EPS = float(np.float32(1e-4))
EPS2D = 0.3
REL = 1e-4  # "near a threshold": within this relative distance

torch.set_num_threads(1)


def torch_project(means, quats, scales, viewmats, Ks, width, height, radii, eps2d):
    """Differentiable part of the projection; radii (numpy) only guard the untaken branches."""
    covars, _ = _quat_scale_to_covar_preci(quats, scales, compute_preci=False, triu=False)
    means_c, covars_c = _world_to_cam(means, covars, viewmats)
    means2d, cov2d = _persp_proj(means_c, covars_c, Ks, width, height)
    eps = torch.tensor(eps2d, dtype=means.dtype)
    c00 = cov2d[..., 0, 0] + eps
    c11 = cov2d[..., 1, 1] + eps
    c01 = cov2d[..., 0, 1]
    c10 = cov2d[..., 1, 0]
    det = c00 * c11 - c01 * c10
    visible = torch.from_numpy(radii[..., 0] > 0)
    det = torch.where(visible & (det > 0), det, torch.ones_like(det))
    conics = torch.stack([c11 / det, -c01 / det, c00 / det], -1)
    return means2d, conics, means_c[..., 2], means_c


def torch_rasterize(means2d, conics, depths, opacities, colors, isects, width, height, bg, alpha_max, stats=None):
    """Compositing, differentiable in means2d, conics, depths, opacities and colours.

    stats (a dict) collects per-Gaussian near-threshold flags and the discrete decisions."""
    dt = means2d.dtype
    C = means2d.shape[0]
    ch = colors.shape[-1]
    tw, th = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    amax = torch.tensor(alpha_max, dtype=dt)
    lj, li = np.meshgrid(np.arange(TILE), np.arange(TILE))
    lj, li = lj.ravel(), li.ravel()
    zero = torch.zeros((), dtype=dt)
    out_c, out_a, out_d = [], [], []
    for c in range(C):
        tiles, ids = isects[c]
        tc, ta, td = [], [], []
        for t in range(tw * th):
            tx, ty = t % tw, t // tw
            jj, ii = lj + tx * TILE, li + ty * TILE
            px = torch.from_numpy(jj.astype(np.float32) + np.float32(0.5)).to(dt)
            py = torch.from_numpy(ii.astype(np.float32) + np.float32(0.5)).to(dt)
            inside = torch.from_numpy((ii < height) & (jj < width))
            done = ~inside
            T = torch.ones(TILE * TILE, dtype=dt)
            pix = torch.zeros((TILE * TILE, ch), dtype=dt)
            dep = torch.zeros(TILE * TILE, dtype=dt)
            fpix, uses = np.zeros(TILE * TILE, bool), []
            for g in ids[tiles == t]:
                g = int(g)
                con, xy, opac = conics[c, g], means2d[c, g], opacities[g]
                dx, dy = xy[0] - px, xy[1] - py
                sigma = 0.5 * (con[0] * dx * dx + con[2] * dy * dy) + con[1] * dx * dy
                neg = sigma < 0
                raw = opac * torch.exp(-torch.where(neg, zero, sigma))
                alpha = torch.where(raw <= amax, raw, amax)
                skip = neg | (alpha < ALPHA_THRESHOLD) | done
                next_T = T * (1.0 - alpha)
                stop = (~skip) & (next_T <= T_EPS)
                use = (~skip) & (~stop)
                if stats is not None:
                    ev = ~done
                    a_d, r_d, n_d = alpha.detach(), raw.detach(), next_T.detach()
                    near = ev & ((a_d - ALPHA_THRESHOLD).abs() <= REL * ALPHA_THRESHOLD)
                    near |= ev & ~neg & ((r_d - alpha_max).abs() <= REL * alpha_max)
                    near |= ev & ~skip & ((n_d - T_EPS).abs() <= REL * T_EPS)
                    if bool(near.any()):
                        stats["near"][g] = 1.0
                        fpix |= near.numpy()
                    uses.append((g, use.numpy().copy()))
                    stats["neg_sigma"] += int((ev & neg).sum())
                    stats["clamped"] += int((ev & ~skip & (r_d > alpha_max)).sum())
                    stats["stopped"] += int(stop.sum())
                    stats["decisions"].append(torch.stack([use, stop]).numpy().copy())
                done = done | stop
                vis = alpha * T
                pix = pix + torch.where(use[:, None], colors[g][None, :] * vis[:, None], zero)
                dep = dep + torch.where(use, depths[c, g] * vis, zero)
                T = torch.where(use, next_T, T)
            for g, u in uses:  # composited at a pixel where some decision is near its threshold
                if (u & fpix).any():
                    stats["shared"][g] = 1.0
            a = 1.0 - T
            safe = torch.where(a > 0, a, torch.ones_like(a))
            tc.append(pix + T[:, None] * bg[None, :])
            ta.append(a)
            td.append(torch.where(T < 1, dep / safe, zero))
        crop = lambda x, k: x.reshape(th, tw, TILE, TILE, k).permute(0, 2, 1, 3, 4).reshape(th * TILE, tw * TILE, k)[:height, :width]
        out_c.append(crop(torch.stack(tc), ch))
        out_a.append(crop(torch.stack(ta)[..., None], 1)[..., 0])
        out_d.append(crop(torch.stack(td)[..., None], 1)[..., 0])
    return torch.stack(out_c), torch.stack(out_a), torch.stack(out_d)


class Case:
    def __init__(self, name, means, quats, scales, opacities, colors, viewmats, width, height, fx, fy, cx, cy, bg, alpha_max, seed):
        self.name, self.width, self.height = name, width, height
        self.fx, self.fy, self.cx, self.cy, self.alpha_max = fx, fy, cx, cy, alpha_max
        f32 = lambda a: np.ascontiguousarray(a, np.float32)
        self.means, self.quats, self.scales = f32(means), f32(quats), f32(scales)
        self.opacities, self.colors, self.viewmats, self.bg = f32(opacities), f32(colors), f32(viewmats), f32(bg)
        C = self.viewmats.shape[0]
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float32)
        self.Ks = np.broadcast_to(K, (C, 3, 3)).copy()
        # discrete part, detached, exactly as the forward golden
        m2d, con, dep, radii = gsplat_golden.project(self.means, self.quats, self.scales, self.opacities, self.viewmats, self.Ks,
                                                     width, height, eps2d=EPS2D)
        self.radii = radii
        self.isects = gsplat_golden.isect_tiles(m2d, radii, dep, width, height)
        self.np_out = gsplat_golden.rasterize(m2d, con, dep, self.opacities, self.colors, self.isects, width, height, self.bg, alpha_max)
        rng = np.random.default_rng(seed)
        ch = self.colors.shape[1]
        self.wc = f32(rng.standard_normal((C, height, width, ch)))
        self.wa = f32(rng.standard_normal((C, height, width)))
        self.wd = f32(rng.standard_normal((C, height, width)) * 0.1)

    def params(self, dtype):
        return [torch.tensor(a, dtype=dtype, requires_grad=True) for a in (self.means, self.quats, self.scales, self.opacities, self.colors)]

    def forward(self, params, stats=None):
        means, quats, scales, opac, colors = params
        dt = means.dtype
        vm, Ks = torch.from_numpy(self.viewmats).to(dt), torch.from_numpy(self.Ks).to(dt)
        m2d, con, dep, _ = torch_project(means, quats, scales, vm, Ks, self.width, self.height, self.radii,
                                         float(np.float32(EPS2D)) if dt == torch.float64 else EPS2D)
        return torch_rasterize(m2d, con, dep, opac, colors, self.isects, self.width, self.height,
                               torch.from_numpy(self.bg).to(dt), float(np.float32(self.alpha_max)), stats)

    def loss(self, outs):
        oc, oa, od = outs
        dt = oc.dtype
        return (oc * torch.from_numpy(self.wc).to(dt)).sum() + (oa * torch.from_numpy(self.wa).to(dt)).sum() + \
            (od * torch.from_numpy(self.wd).to(dt)).sum()

    def clamp_flags(self):
        """Gaussians seen by a camera with |x/z| or |y/z| within REL of the Jacobian-clamp limit."""
        with torch.no_grad():
            covars, _ = _quat_scale_to_covar_preci(torch.from_numpy(self.quats), torch.from_numpy(self.scales), compute_preci=False)
            means_c, _ = _world_to_cam(torch.from_numpy(self.means), covars, torch.from_numpy(self.viewmats))
        mc = means_c.numpy()
        W, H, fx, fy, cx, cy = [np.float32(v) for v in (self.width, self.height, self.fx, self.fy, self.cx, self.cy)]
        tfx, tfy = np.float32(0.5) * W / fx, np.float32(0.5) * H / fy
        lims = [((W - cx) / fx + np.float32(0.3) * tfx, cx / fx + np.float32(0.3) * tfx),
                ((H - cy) / fy + np.float32(0.3) * tfy, cy / fy + np.float32(0.3) * tfy)]
        flag = np.zeros(mc.shape[1], bool)
        active = np.zeros(mc.shape[1], bool)
        for k in range(2):
            r = mc[..., k] / mc[..., 2]
            lp, ln = lims[k]
            vis = self.radii[..., 0] > 0
            near = (np.abs(r - lp) <= REL * lp) | (np.abs(r + ln) <= REL * ln)
            flag |= (vis & near).any(0)
            active |= (vis & ((r > lp) | (r < -ln))).any(0)
        return flag, active


def grads(case, dtype, stats=None):
    params = case.params(dtype)
    outs = case.forward(params, stats)
    L = case.loss(outs)
    L.backward()
    return outs, L, [p.grad.detach().numpy() for p in params]


def fd_check(case, g64, picks, h=1e-6):
    """Central differences in float64 against the float64 autograd gradient.

    Besides D(h), the Richardson extrapolation R = (4 D(h/2) - D(h)) / 3 is computed: near
    the near plane (z ~ 0.01, scales ~ 1e-3) D(h)'s O(h^2) error reaches ~1e-6 by itself,
    while R carries more rounding noise where the gradient is small; the better of the two
    must agree to 1e-6 relative (denominator at least 1e-2: FD rounding noise is ~1e-8 absolute)."""
    worst = 0.0
    base = case.params(torch.float64)
    names = ["means", "quats", "scales", "opacities", "colors"]

    def central(pi, idx, step):
        vals = []
        for s in (1.0, -1.0):
            p = [b.detach().clone() for b in base]
            p[pi][idx] += s * step
            with torch.no_grad():
                vals.append(float(case.loss(case.forward(p))))
        return (vals[0] - vals[1]) / (2 * step)

    for (pi, idx) in picks:
        d1 = central(pi, idx, h)
        d2 = central(pi, idx, h / 2)
        fd = (4 * d2 - d1) / 3
        ad = float(g64[pi][idx])
        floor = 1e-2
        rel1 = abs(d1 - ad) / max(abs(ad), floor)
        rel2 = abs(fd - ad) / max(abs(ad), floor)
        rel = min(rel1, rel2)
        worst = max(worst, rel)
        print(f"    fd {names[pi]}{list(idx)}: autograd {ad:+.10e} D(h) {d1:+.10e} rel {rel1:.2e}, R rel {rel2:.2e}")
        assert rel <= 1e-6, (case.name, pi, idx, fd, ad)
    return worst


def run_case(outdir, case, fd=0):
    """fd: how many Gaussians (not near a threshold) to check by finite differences."""
    print(f"== {case.name}: n={case.means.shape[0]} cameras={case.viewmats.shape[0]} ch={case.colors.shape[1]} "
          f"{case.width}x{case.height} visible={int((case.radii[..., 0] > 0).sum())}")
    N = case.means.shape[0]
    st32 = {"near": np.zeros(N, np.float32), "shared": np.zeros(N, np.float32), "neg_sigma": 0, "clamped": 0, "stopped": 0, "decisions": []}
    st64 = {"near": np.zeros(N, np.float32), "shared": np.zeros(N, np.float32), "neg_sigma": 0, "clamped": 0, "stopped": 0, "decisions": []}
    outs32, L32, g32 = grads(case, torch.float32, st32)
    outs64, L64, g64 = grads(case, torch.float64, st64)
    # forward: torch float32 against the numpy port
    diffs = [float(np.abs(o.detach().numpy() - n).max()) for o, n in zip(outs32, case.np_out)]
    # depth = accumulated z / (1 - T): where 1 - T is small (a faint edge), one ulp of T
    # (exp's last bit differs between torch and numpy) is amplified by 1 / (1 - T); so
    # depths are compared as accumulated depth, depth * (1 - T), the quantity composited.
    dacc = float(np.abs(outs32[2].detach().numpy() * case.np_out[1] - case.np_out[2] * case.np_out[1]).max())
    print(f"  forward |torch - numpy| max: colors {diffs[0]:.2e} alphas {diffs[1]:.2e} depths {diffs[2]:.2e} "
          f"(depth*alpha {dacc:.2e})")
    assert max(diffs[0], diffs[1], dacc) <= 1e-6, (diffs, dacc)
    d64 = [float(np.abs(o.detach().numpy() - n).max()) for o, n in zip(outs64, case.np_out)]
    print(f"  forward |f64 - numpy f32| max: colors {d64[0]:.2e} alphas {d64[1]:.2e} depths {d64[2]:.2e}")
    mism = sum(int((a != b).sum()) for a, b in zip(st32["decisions"], st64["decisions"]))
    print(f"  pixel decisions differing f32 vs f64: {mism}; clamped at alpha_max: {st32['clamped']}, "
          f"stopped at T<=1e-4: {st32['stopped']}, sigma<0: {st32['neg_sigma']}")
    print(f"  loss f32 {float(L32.detach()):.8f} f64 {float(L64.detach()):.12f}")
    cflag, cactive = case.clamp_flags()
    near = np.maximum(st32["near"], cflag.astype(np.float32))
    ok = near == 0
    print(f"  near_threshold: {int(near.sum())} of {N} (pixel rules {int(st32['near'].sum())}, clamp boundary {int(cflag.sum())}); "
          f"Jacobian clamp active for {int(cactive.sum())}; "
          f"not flagged but composited at a flagged pixel: {int(((st32['shared'] > 0) & ok).sum())}")
    names = ["v_means", "v_quats", "v_scales", "v_opacities", "v_colors"]
    for nm, a, b in zip(names, g32, g64):
        scale = max(float(np.abs(b).max()), 1e-30)
        d = np.abs(a - b).reshape(a.shape[0], -1)
        e = (d / np.maximum(np.abs(b).reshape(d.shape), 1e-2 * scale))[ok]
        print(f"  {nm:12s} max|g64| {scale:.3e}  max|g32-g64|/max|g64|: all {d.max() / scale:.2e}  "
              f"not-near {d[ok].max() / scale if ok.any() else 0:.2e}  elementwise (floor 1e-2 max) not-near "
              f"max {e.max() if e.size else 0:.2e} median {np.median(e) if e.size else 0:.2e}")
    if fd:
        rng = np.random.default_rng(1)
        cand = [g for g in np.flatnonzero(ok) if np.abs(g64[0][g]).max() > 0]
        picks = []
        for g in rng.choice(cand, min(int(fd), len(cand)), replace=False):
            g = int(g)
            picks += [(0, (g, int(rng.integers(3)))), (1, (g, int(rng.integers(4)))), (2, (g, int(rng.integers(3)))),
                      (3, (g,)), (4, (g, int(rng.integers(case.colors.shape[1]))))]
        print(f"  finite differences (h=1e-6, float64): worst rel {fd_check(case, g64, picks):.2e}")

    C = case.viewmats.shape[0]
    arrays = {
        "means": case.means, "quats": case.quats, "scales": case.scales, "opacities": case.opacities, "colors": case.colors,
        "viewmats": case.viewmats, "background": case.bg,
        "w_colors": case.wc, "w_alphas": case.wa, "w_depths": case.wd,
        "render_colors": outs32[0].detach().numpy(), "render_alphas": outs32[1].detach().numpy(), "render_depths": outs32[2].detach().numpy(),
    }
    for nm, a in zip(names, g32):
        arrays[nm] = a
    for nm, a in zip(names, g64):
        arrays[nm + "_f64"] = a
    arrays["near_threshold"] = near
    meta = {"name": case.name, "n": int(N), "cameras": C, "channels": int(case.colors.shape[1]), "width": case.width,
            "height": case.height, "fx": case.fx, "fy": case.fy, "cx": case.cx, "cy": case.cy, "alpha_max": case.alpha_max,
            "eps2d": EPS2D, "arrays": []}
    with open(os.path.join(outdir, case.name + ".bin"), "wb") as f:
        for k, a in arrays.items():
            a = np.ascontiguousarray(a, dtype="<f4")
            meta["arrays"].append({"name": k, "shape": list(a.shape), "count": int(a.size)})
            f.write(a.tobytes())
    with open(os.path.join(outdir, case.name + ".json"), "w") as f:
        json.dump(meta, f, indent=1)


def main():
    outdir = sys.argv[1]
    os.makedirs(outdir, exist_ok=True)
    rng = np.random.default_rng(0)
    cam0 = np.eye(4, dtype=np.float32)[None]
    habitat = gsplat_golden.habitat_viewmat

    # One anisotropic rotated Gaussian straight ahead (as the forward golden's "one").
    run_case(outdir, Case("one", [[0.1, -0.05, 2.0]], [[0.9, 0.1, -0.2, 0.3]], [[0.2, 0.1, 0.15]], [0.8], [[0.9, 0.4, 0.1]],
                          cam0, 32, 32, 30.0, 30.0, 16.0, 16.0, [0.0, 0.0, 0.0], 0.999, seed=10), fd=3)

    # ~25 overlapping Gaussians, opacities up to 0.99 over alpha_max 0.95 (clamped centres),
    # stacks that stop at T <= 1e-4; partial tiles in x and y; background set.
    n = 25
    means = np.stack([rng.uniform(-0.45, 0.45, n), rng.uniform(-0.25, 0.25, n), rng.uniform(1.2, 2.2, n)], 1)
    opac = rng.uniform(0.5, 0.99, n)
    opac[:8] = 0.99
    run_case(outdir, Case("overlap", means, rng.normal(size=(n, 4)), np.exp(rng.uniform(np.log(0.08), np.log(0.3), (n, 3))), opac,
                          rng.uniform(0, 1, (n, 3)), cam0, 40, 24, 32.0, 32.0, 20.0, 12.0, [0.1, 0.2, 0.3], 0.95, seed=11), fd=3)

    # Centres outside the image (beyond the 1.3 x half-FOV clamp on all four sides, and
    # between the image edge and the clamp) with extents reaching in; some just in front
    # of the near plane (0.01).
    # (x/z, y/z) in units of the clamp limit 1.3 * 16 / 28, and z
    lim = 1.3 * 16.0 / 28.0
    rz = [(1.15, 0.1, 1.0), (-1.3, -0.2, 1.2), (0.05, 1.2, 0.9),  # clamped in x+, x-, y+
          (-0.1, -1.0, 1.1),  # y/z on the y- limit itself (a tie: flagged near_threshold)
          (1.4, 1.25, 1.3), (-1.25, -1.15, 1.0),  # clamped in x and y
          (0.85, -0.3, 1.0), (-0.4, 0.9, 1.2),  # outside the image, inside the clamp
          (0.3, -0.2, 0.05), (-0.01, 0.015, 0.02), (1.2, 0.0, 0.03), (0.2, 0.1, 0.0105),  # near the near plane
          (0.0, 0.0, 1.5)]
    m = [[x * lim * z, y * lim * z, z] for x, y, z in rz]
    sc = [[0.35, 0.25, 0.3], [0.4, 0.3, 0.2], [0.3, 0.35, 0.25], [0.25, 0.4, 0.3], [0.5, 0.45, 0.4], [0.45, 0.4, 0.5],
          [0.2, 0.15, 0.2], [0.15, 0.2, 0.1], [0.004, 0.003, 0.002], [0.0015, 0.001, 0.002], [0.006, 0.004, 0.003],
          [0.001, 0.0008, 0.0012], [0.2, 0.2, 0.2]]
    n = len(m)
    run_case(outdir, Case("frustum_edge", m, rng.normal(size=(n, 4)), sc, rng.uniform(0.4, 0.95, n), rng.uniform(0, 1, (n, 3)),
                          cam0, 32, 32, 28.0, 28.0, 16.0, 16.0, [0.0, 0.0, 0.0], 0.999, seed=12), fd=13)

    # 80 Gaussians, 8 normal-distributed feature channels, background, 2 cameras; a small
    # image (one partial tile) to keep the fixtures small.
    n = 80
    means = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(0.5, 4, n)], 1)
    means = np.concatenate([means[:60], means[60:] * np.array([1, 1, -1])])  # the last 20 face the second camera
    run_case(outdir, Case("features_8", means, rng.normal(size=(n, 4)), np.exp(rng.uniform(np.log(0.05), np.log(0.4), (n, 3))),
                          rng.uniform(0.05, 1, n), rng.normal(size=(n, 8)), np.stack([cam0[0], habitat([0, 0, 0.3], 3.0)]),
                          20, 8, 10.0, 10.0, 10.0, 4.0, rng.normal(size=8) * 0.1, 0.999, seed=13), fd=3)

    # 200 random Gaussians around two Habitat views, 40x24, fx = fy = 20.
    n = 200
    r = rng.uniform(0.8, 5.0, n)
    a = rng.uniform(-0.9, 1.5, n)
    means = np.stack([r * np.cos(a), rng.uniform(0.0, 2.5, n), r * np.sin(a)], 1)
    views = np.stack([habitat([0.2, 1.25, -0.1], h) for h in (0.4, 0.4 - math.pi / 3)])
    run_case(outdir, Case("random_200", means, rng.normal(size=(n, 4)), np.exp(rng.uniform(np.log(0.02), np.log(0.4), (n, 3))),
                          rng.uniform(0.0, 1.0, n), rng.uniform(0, 1, (n, 3)), views, 40, 24, 20.0, 20.0, 20.0, 12.0,
                          [0.0, 0.0, 0.0], 0.999, seed=14), fd=3)


if __name__ == "__main__":
    main()
