//! The splatter's backward pass, with gsplat 1.5.3's backward semantics, on the CPU.
//!
//! Mirrors the forward stage by stage in reverse, under the forward's names with `_bwd`
//! (what a WGSL port implements kernel by kernel):
//! - [`rasterize_bwd`] (gsplat's `rasterize_to_pixels_bwd`): per tile, Gaussians replayed
//!   back to front from each pixel's final transmittance and last composited Gaussian, with
//!   the forward's culls (σ < 0, α < 1/255, the contribution rectangle, the stop at
//!   T ≤ 1e-4) and the α clamp at `alpha_max` (no gradient to σ or opacity where it binds).
//!   Each (tile, Gaussian) pair writes its partial sums into its own slot, and
//!   [`reduce_pairs`] adds them per Gaussian in pair order: the same bits with any thread
//!   count (a GPU would use atomics or a segmented sum over the same slots).
//! - [`project_bwd`] (gsplat's `projection_ewa_3dgs_fused_bwd`): the conic's inverse, the
//!   eps2d-blurred 2D covariance, the EWA Jacobian with its clamp at 1.3 × the half-FOV
//!   tangent, world → camera, Σ = R S Sᵀ Rᵀ and the quaternion's normalisation.
//!
//! Expected depth (the `depth` output) is Σ z·α·T / (1 − T), as gsplat's `RGB+ED` divides
//! the accumulated depth by alpha; its gradient reaches both the accumulated depth (an extra
//! channel carrying z) and alpha.

use rayon::prelude::*;

use super::{
    contribution_rect, quat_scale_to_covar, quat_to_rotmat, rasterize_recorded, transpose, FovLimits, Gaussians,
    Intersection, Projected, Real, SplatCamera, SplatImage, SplatSettings, ALPHA_THRESHOLD, TILE_SIZE,
};

/// What the forward keeps for the backward.
#[derive(Debug, Clone)]
pub struct ForwardState<S = f32> {
    pub projected: Vec<Projected<S>>,
    pub pairs: Vec<Intersection>,
    pub ranges: Vec<(u32, u32)>,
    /// Per pixel: the final transmittance T.
    pub transmittance: Vec<S>,
    /// Per pixel: one past the index in `pairs` of the last Gaussian composited; 0 = none.
    pub last_ids: Vec<u32>,
}

/// Renders one view and keeps the state [`render_view_bwd`] needs.
pub fn render_view_recorded<S: Real>(
    g: &Gaussians<S>,
    cam: &SplatCamera,
    settings: &SplatSettings,
) -> (SplatImage<S>, ForwardState<S>) {
    let projected = super::project(g, cam, settings);
    let mut pairs = super::bin_tiles(&projected, cam);
    super::sort_intersections(&mut pairs);
    let (tw, th) = cam.tiles();
    let ranges = super::tile_ranges(&pairs, tw * th);
    let (img, transmittance, last_ids) = rasterize_recorded(g, &projected, &pairs, &ranges, cam, settings);
    (img, ForwardState { projected, pairs, ranges, transmittance, last_ids })
}

/// The gradient of a loss with respect to one view's outputs. An empty vector means zero.
#[derive(Debug, Clone, Default)]
pub struct ImageGrads<S = f32> {
    /// H × W × channels.
    pub colour: Vec<S>,
    /// H × W.
    pub alpha: Vec<S>,
    /// H × W, of the expected depth.
    pub depth: Vec<S>,
}

/// The gradient with respect to every Gaussian parameter, laid out as [`Gaussians`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GaussianGrads<S = f32> {
    pub means: Vec<[S; 3]>,
    /// With respect to the quaternion as given (before normalisation).
    pub quats: Vec<[S; 4]>,
    pub scales: Vec<[S; 3]>,
    pub opacities: Vec<S>,
    pub features: Vec<S>,
    pub channels: usize,
}

impl<S: Real> GaussianGrads<S> {
    pub fn zeros(n: usize, channels: usize) -> Self {
        let z = S::zero();
        GaussianGrads {
            means: vec![[z; 3]; n],
            quats: vec![[z; 4]; n],
            scales: vec![[z; 3]; n],
            opacities: vec![z; n],
            features: vec![z; n * channels],
            channels,
        }
    }

    /// Adds another view's gradient (views of the same Gaussians sum).
    pub fn add(&mut self, o: &GaussianGrads<S>) {
        let add = |a: &mut [S], b: &[S]| a.iter_mut().zip(b).for_each(|(x, y)| *x += *y);
        for i in 0..self.means.len() {
            add(&mut self.means[i], &o.means[i]);
            add(&mut self.quats[i], &o.quats[i]);
            add(&mut self.scales[i], &o.scales[i]);
        }
        add(&mut self.opacities, &o.opacities);
        add(&mut self.features, &o.features);
    }
}

/// The gradient with respect to one projected Gaussian (what [`rasterize_bwd`] returns and
/// [`project_bwd`] takes).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ProjectedGrads<S = f32> {
    pub mean2d: [S; 2],
    pub conic: [S; 3],
    pub depth: S,
}

/// Per-pair partial sums: mean2d (2), conic (3), opacity, depth, then the channels.
const PAIR_FIXED: usize = 7;

/// Stage 5 backward: per tile, back to front. Returns the 2D gradients per Gaussian and the
/// gradients of opacity and features (N × channels).
pub fn rasterize_bwd<S: Real>(
    g: &Gaussians<S>,
    state: &ForwardState<S>,
    image: &SplatImage<S>,
    cam: &SplatCamera,
    settings: &SplatSettings,
    grads: &ImageGrads<S>,
) -> (Vec<ProjectedGrads<S>>, Vec<S>, Vec<S>) {
    let (w, h, ch) = (cam.width as usize, cam.height as usize, g.channels);
    let (tw, _) = cam.tiles();
    let ts = TILE_SIZE as usize;
    let stride = PAIR_FIXED + ch;
    let (zero, one, half) = (S::zero(), S::one(), S::lit(0.5));
    let (alpha_max, threshold) = (S::lit_f32(settings.alpha_max), S::lit_f32(ALPHA_THRESHOLD));
    let bg: Vec<S> = (0..ch).map(|k| S::lit_f32(settings.background.get(k).copied().unwrap_or(0.0))).collect();
    let at = |v: &[S], i: usize| v.get(i).copied().unwrap_or(zero);

    let mut slots = vec![zero; state.pairs.len() * stride];
    // Each tile owns the slots of its own (contiguous) pair range.
    let mut tile_slots: Vec<&mut [S]> = Vec::with_capacity(state.ranges.len());
    let mut rest: &mut [S] = &mut slots;
    let mut cursor = 0usize;
    for &(start, end) in &state.ranges {
        debug_assert_eq!(start as usize, cursor);
        let (head, tail) = rest.split_at_mut((end - start) as usize * stride);
        tile_slots.push(head);
        rest = tail;
        cursor = end as usize;
    }
    tile_slots.into_par_iter().enumerate().for_each(|(t, out)| {
        let (start, end) = state.ranges[t];
        if start == end {
            return;
        }
        let (tx, ty) = (t % tw as usize, t / tw as usize);
        let (x0, y0) = (tx * ts, ty * ts);
        let (x1, y1) = ((x0 + ts).min(w), (y0 + ts).min(h));
        // Per pixel of the tile: upstream gradients, final T, the running T, and the dot of
        // the accumulated (colour, depth) behind the current Gaussian with the upstream
        // gradient (gsplat keeps the accumulated vector; only its dot product is used).
        let n = ts * ts;
        let mut v_colour = vec![zero; n * ch];
        let mut v_depth_acc = vec![zero; n];
        let mut v_alpha_out = vec![zero; n];
        let mut bg_dot = vec![zero; n];
        let mut t_final = vec![one; n];
        let mut trans = vec![one; n];
        let mut behind_dot = vec![zero; n];
        let mut last = vec![0u32; n];
        for i in y0..y1 {
            for j in x0..x1 {
                let (l, p) = ((i - y0) * ts + (j - x0), i * w + j);
                for k in 0..ch {
                    v_colour[l * ch + k] = at(&grads.colour, p * ch + k);
                    bg_dot[l] += bg[k] * v_colour[l * ch + k];
                }
                let t = state.transmittance[p];
                let (gd, mut ga) = (at(&grads.depth, p), at(&grads.alpha, p));
                // depth = acc / (1 − T): d/d acc = 1/(1 − T), d/d(1 − T) = −depth/(1 − T).
                if t < one && gd != zero {
                    let a = one - t;
                    v_depth_acc[l] = gd / a;
                    ga = ga - gd * image.depth[p] / a;
                }
                v_alpha_out[l] = ga;
                t_final[l] = t;
                trans[l] = t;
                last[l] = state.last_ids[p];
            }
        }
        let mut v_feat = vec![zero; ch];
        for (k, isect) in (start..end).zip(&state.pairs[start as usize..end as usize]).rev() {
            let gi = isect.gaussian as usize;
            let p = &state.projected[gi];
            let opac = g.opacities[gi];
            let r = contribution_rect(p, opac);
            let (rx0, ry0) = (r[0].max(x0 as i64) as usize, r[1].max(y0 as i64) as usize);
            let (rx1, ry1) =
                (r[2].min(x1 as i64).max(rx0 as i64) as usize, r[3].min(y1 as i64).max(ry0 as i64) as usize);
            if rx0 >= rx1 || ry0 >= ry1 {
                continue;
            }
            let f = &g.features[gi * ch..(gi + 1) * ch];
            let c = p.conic;
            let (mut v_xy, mut v_conic, mut v_op, mut v_z) = ([zero; 2], [zero; 3], zero, zero);
            v_feat.iter_mut().for_each(|v| *v = zero);
            let mut touched = false;
            for i in ry0..ry1 {
                let ly = i - y0;
                let dy = p.mean2d[1] - (S::lit_f32(i as f32) + half);
                for j in rx0..rx1 {
                    let l = ly * ts + (j - x0);
                    if k >= last[l] {
                        continue;
                    }
                    // The forward's arithmetic, so the same Gaussians are skipped.
                    let dx = p.mean2d[0] - (S::lit_f32(j as f32) + half);
                    let sigma = half * (c[0] * dx * dx + c[2] * dy * dy) + c[1] * dx * dy;
                    let vis = (-sigma).exp();
                    let a = alpha_max.min(opac * vis);
                    if sigma < zero || a < threshold {
                        continue;
                    }
                    touched = true;
                    let ra = one / (one - a);
                    trans[l] *= ra;
                    let t = trans[l];
                    let fac = a * t;
                    let vc = &v_colour[l * ch..(l + 1) * ch];
                    let mut f_dot = p.depth * v_depth_acc[l];
                    for q in 0..ch {
                        f_dot += f[q] * vc[q];
                        v_feat[q] += fac * vc[q];
                    }
                    v_z += fac * v_depth_acc[l];
                    let tf = t_final[l];
                    let v_alpha = f_dot * t - behind_dot[l] * ra + tf * ra * v_alpha_out[l] - tf * ra * bg_dot[l];
                    if opac * vis <= alpha_max {
                        let v_sigma = -opac * vis * v_alpha;
                        v_conic[0] += half * v_sigma * dx * dx;
                        v_conic[1] += v_sigma * dx * dy;
                        v_conic[2] += half * v_sigma * dy * dy;
                        v_xy[0] += v_sigma * (c[0] * dx + c[1] * dy);
                        v_xy[1] += v_sigma * (c[1] * dx + c[2] * dy);
                        v_op += vis * v_alpha;
                    }
                    behind_dot[l] += fac * f_dot;
                }
            }
            if touched {
                let s = &mut out[(k - start) as usize * stride..(k - start + 1) as usize * stride];
                s[..PAIR_FIXED].copy_from_slice(&[v_xy[0], v_xy[1], v_conic[0], v_conic[1], v_conic[2], v_op, v_z]);
                s[PAIR_FIXED..].copy_from_slice(&v_feat);
            }
        }
    });
    reduce_pairs(&state.pairs, &slots, g.len(), ch)
}

/// Sums the per-pair slots per Gaussian, in pair order.
pub fn reduce_pairs<S: Real>(
    pairs: &[Intersection],
    slots: &[S],
    n: usize,
    ch: usize,
) -> (Vec<ProjectedGrads<S>>, Vec<S>, Vec<S>) {
    let stride = PAIR_FIXED + ch;
    let mut v2d = vec![ProjectedGrads::default(); n];
    let mut v_op = vec![S::zero(); n];
    let mut v_feat = vec![S::zero(); n * ch];
    for (k, isect) in pairs.iter().enumerate() {
        let s = &slots[k * stride..(k + 1) * stride];
        let gi = isect.gaussian as usize;
        let d = &mut v2d[gi];
        d.mean2d[0] += s[0];
        d.mean2d[1] += s[1];
        d.conic[0] += s[2];
        d.conic[1] += s[3];
        d.conic[2] += s[4];
        v_op[gi] += s[5];
        d.depth += s[6];
        for (a, b) in v_feat[gi * ch..(gi + 1) * ch].iter_mut().zip(&s[PAIR_FIXED..]) {
            *a += *b;
        }
    }
    (v2d, v_op, v_feat)
}

/// The quaternion's gradient from the rotation matrix's (row-major), through the
/// normalisation.
fn quat_to_rotmat_bwd<S: Real>(q: [S; 4], v_r: &[[S; 3]; 3]) -> [S; 4] {
    let two = S::lit(2.0);
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    let v = v_r;
    let vw = two * (-z * v[0][1] + y * v[0][2] + z * v[1][0] - x * v[1][2] - y * v[2][0] + x * v[2][1]);
    let vx = two
        * (y * v[0][1] + z * v[0][2] + y * v[1][0] - two * x * v[1][1] - w * v[1][2] + z * v[2][0] + w * v[2][1]
            - two * x * v[2][2]);
    let vy = two
        * (-two * y * v[0][0] + x * v[0][1] + w * v[0][2] + x * v[1][0] + z * v[1][2] - w * v[2][0] + z * v[2][1]
            - two * y * v[2][2]);
    let vz = two
        * (-two * z * v[0][0] - w * v[0][1] + x * v[0][2] + w * v[1][0] - two * z * v[1][1]
            + y * v[1][2]
            + x * v[2][0]
            + y * v[2][1]);
    let dot = vw * w + vx * x + vy * y + vz * z;
    [(vw - dot * w) / n, (vx - dot * x) / n, (vy - dot * y) / n, (vz - dot * z) / n]
}

/// Stage 1 backward for one Gaussian: the gradients of its mean, quaternion and scales from
/// those of its mean2d, conic and depth. Culled Gaussians get zeros.
pub fn project_gaussian_bwd<S: Real>(
    mean: [S; 3],
    quat: [S; 4],
    scale: [S; 3],
    projected: &Projected<S>,
    v: &ProjectedGrads<S>,
    cam: &SplatCamera,
) -> ([S; 3], [S; 4], [S; 3]) {
    let (zero, half, two) = (S::zero(), S::lit(0.5), S::lit(2.0));
    if projected.radius[0] <= 0 || projected.radius[1] <= 0 {
        return ([zero; 3], [zero; 4], [zero; 3]);
    }
    let r = &cam.rotation.map(|row| row.map(S::lit_f32));
    let t = cam.translation.map(S::lit_f32);
    let mc = [0, 1, 2].map(|i| r[i][0] * mean[0] + r[i][1] * mean[1] + r[i][2] * mean[2] + t[i]);
    let covar = quat_scale_to_covar(quat, scale);
    let covar_c = super::mat_mul(&super::mat_mul(r, &covar), &transpose(r));
    let lims = FovLimits::<S>::new(cam);
    let (fx, fy) = (lims.fx, lims.fy);
    let (lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg) = (lims.x_pos, lims.x_neg, lims.y_pos, lims.y_neg);
    let (x, y, z) = (mc[0], mc[1], mc[2]);
    let rz = S::one() / z;
    let rz2 = rz * rz;
    let rz3 = rz2 * rz;
    let tx = z * lim_x_pos.min((-lim_x_neg).max(x * rz));
    let ty = z * lim_y_pos.min((-lim_y_neg).max(y * rz));
    let j = [[fx * rz, zero, -fx * tx * rz2], [zero, fy * rz, -fy * ty * rz2]];

    // conic = inverse(cov2d + eps2d·I): v_cov2d = −Q v_Q Q, the conic's off-diagonal
    // entry standing for both symmetric entries.
    let q = [[projected.conic[0], projected.conic[1]], [projected.conic[1], projected.conic[2]]];
    let vq = [[v.conic[0], half * v.conic[1]], [half * v.conic[1], v.conic[2]]];
    let mut qvq = [[zero; 2]; 2];
    for a in 0..2 {
        for b in 0..2 {
            let mut s = zero;
            for m in 0..2 {
                for n in 0..2 {
                    s += q[a][m] * vq[m][n] * q[n][b];
                }
            }
            qvq[a][b] = -s;
        }
    }
    let v_cov2d = qvq;

    // cov2d = J Σc Jᵀ: v_Σc = Jᵀ v_cov2d J, v_J = (v_cov2d + v_cov2dᵀ) J Σc.
    let mut v_covar_c = [[zero; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            let mut s = zero;
            for m in 0..2 {
                for n in 0..2 {
                    s += j[m][a] * v_cov2d[m][n] * j[n][b];
                }
            }
            v_covar_c[a][b] = s;
        }
    }
    let mut jc = [[zero; 3]; 2];
    for a in 0..2 {
        for b in 0..3 {
            jc[a][b] = j[a][0] * covar_c[0][b] + j[a][1] * covar_c[1][b] + j[a][2] * covar_c[2][b];
        }
    }
    let mut v_j = [[zero; 3]; 2];
    for a in 0..2 {
        for b in 0..3 {
            v_j[a][b] = (v_cov2d[a][0] + v_cov2d[0][a]) * jc[0][b] + (v_cov2d[a][1] + v_cov2d[1][a]) * jc[1][b];
        }
    }

    // mean2d = (fx x/z + cx, fy y/z + cy); depth = z.
    let vm = v.mean2d;
    let mut v_mc = [fx * rz * vm[0], fy * rz * vm[1], -(fx * x * vm[0] + fy * y * vm[1]) * rz2 + v.depth];
    // J's dependence on the camera-space mean; tx, ty are clamped (then z·limit).
    if x * rz <= lim_x_pos && x * rz >= -lim_x_neg {
        v_mc[0] += -fx * rz2 * v_j[0][2];
    } else {
        v_mc[2] += -fx * rz3 * v_j[0][2] * tx;
    }
    if y * rz <= lim_y_pos && y * rz >= -lim_y_neg {
        v_mc[1] += -fy * rz2 * v_j[1][2];
    } else {
        v_mc[2] += -fy * rz3 * v_j[1][2] * ty;
    }
    v_mc[2] += -fx * rz2 * v_j[0][0] - fy * rz2 * v_j[1][1]
        + two * fx * tx * rz3 * v_j[0][2]
        + two * fy * ty * rz3 * v_j[1][2];

    // World → camera: v_mean = Rᵀ v_mc; v_Σ = Rᵀ v_Σc R.
    let v_mean = [0, 1, 2].map(|a| r[0][a] * v_mc[0] + r[1][a] * v_mc[1] + r[2][a] * v_mc[2]);
    let v_covar = super::mat_mul(&super::mat_mul(&transpose(r), &v_covar_c), r);

    // Σ = M Mᵀ with M = R(q) diag(s): v_M = (v_Σ + v_Σᵀ) M.
    let rq = quat_to_rotmat(quat);
    let m = [0, 1, 2].map(|a| [0, 1, 2].map(|b| rq[a][b] * scale[b]));
    let mut v_m = [[zero; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            v_m[a][b] = (0..3).map(|c| (v_covar[a][c] + v_covar[c][a]) * m[c][b]).sum();
        }
    }
    let v_rq = [0, 1, 2].map(|a| [0, 1, 2].map(|b| v_m[a][b] * scale[b]));
    let v_scale = [0, 1, 2].map(|b| rq[0][b] * v_m[0][b] + rq[1][b] * v_m[1][b] + rq[2][b] * v_m[2][b]);
    (v_mean, quat_to_rotmat_bwd(quat, &v_rq), v_scale)
}

type ProjectionGrads<S> = (Vec<[S; 3]>, Vec<[S; 4]>, Vec<[S; 3]>);

/// Stage 1 backward over every Gaussian.
pub fn project_bwd<S: Real>(
    g: &Gaussians<S>,
    projected: &[Projected<S>],
    v2d: &[ProjectedGrads<S>],
    cam: &SplatCamera,
) -> ProjectionGrads<S> {
    let out: Vec<([S; 3], [S; 4], [S; 3])> = (0..g.len())
        .into_par_iter()
        .with_min_len(1024)
        .map(|i| project_gaussian_bwd(g.means[i], g.quats[i], g.scales[i], &projected[i], &v2d[i], cam))
        .collect();
    let mut means = Vec::with_capacity(out.len());
    let mut quats = Vec::with_capacity(out.len());
    let mut scales = Vec::with_capacity(out.len());
    for (m, q, s) in out {
        means.push(m);
        quats.push(q);
        scales.push(s);
    }
    (means, quats, scales)
}

/// The gradient of a loss on one view's outputs with respect to every Gaussian parameter.
pub fn render_view_bwd<S: Real>(
    g: &Gaussians<S>,
    cam: &SplatCamera,
    settings: &SplatSettings,
    state: &ForwardState<S>,
    image: &SplatImage<S>,
    grads: &ImageGrads<S>,
) -> GaussianGrads<S> {
    let (v2d, opacities, features) = rasterize_bwd(g, state, image, cam, settings, grads);
    let (means, quats, scales) = project_bwd(g, &state.projected, &v2d, cam);
    GaussianGrads { means, quats, scales, opacities, features, channels: g.channels }
}
