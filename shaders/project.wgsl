// project: every Gaussian into every view of the batch (gsplat's
// projection_ewa_3dgs_fused_fwd_kernel, pinhole), with culling; writes the projected
// Gaussian and its tile count (0 when culled). Dispatch: x over the Gaussians of a view,
// y over the views of the sub-batch.

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> views: array<View>;
@group(0) @binding(2) var<storage, read> means_opacity: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> quats: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> scales: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> projected: array<Projected>;
@group(0) @binding(6) var<storage, read_write> tile_counts: array<u32>;

fn quat_to_rotmat(q: vec4<f32>) -> mat3x3<f32> {
    let n = sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w);
    let w = q.x / n;
    let x = q.y / n;
    let y = q.z / n;
    let z = q.w / n;
    let x2 = x * x;
    let y2 = y * y;
    let z2 = z * z;
    let xy = x * y;
    let xz = x * z;
    let yz = y * z;
    let wx = w * x;
    let wy = w * y;
    let wz = w * z;
    // Columns of the row-major matrix of the CPU code.
    return mat3x3<f32>(
        vec3<f32>(1.0 - 2.0 * (y2 + z2), 2.0 * (xy + wz), 2.0 * (xz - wy)),
        vec3<f32>(2.0 * (xy - wz), 1.0 - 2.0 * (x2 + z2), 2.0 * (yz + wx)),
        vec3<f32>(2.0 * (xz + wy), 2.0 * (yz - wx), 1.0 - 2.0 * (x2 + y2)),
    );
}

// Row-major 3x3 product with the CPU's summation order: out[i][j] = a[i][0] b[0][j] + a[i][1] b[1][j] + a[i][2] b[2][j].
// (Arrays are copied into vars: naga indexes arrays held by value only with constants.)
fn mat_mul(a_in: array<vec3<f32>, 3>, b_in: array<vec3<f32>, 3>) -> array<vec3<f32>, 3> {
    var a = a_in;
    var b = b_in;
    var out: array<vec3<f32>, 3>;
    for (var i = 0u; i < 3u; i++) {
        for (var j = 0u; j < 3u; j++) {
            out[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    return out;
}

fn transpose3(a_in: array<vec3<f32>, 3>) -> array<vec3<f32>, 3> {
    var a = a_in;
    var out: array<vec3<f32>, 3>;
    for (var i = 0u; i < 3u; i++) {
        for (var j = 0u; j < 3u; j++) {
            out[i][j] = a[j][i];
        }
    }
    return out;
}

// Sigma = R S S^T R^T (rows), as quat_scale_to_covar on the CPU.
fn quat_scale_to_covar(q: vec4<f32>, s: vec3<f32>) -> array<vec3<f32>, 3> {
    var rm = quat_to_rotmat(q);
    var m: array<vec3<f32>, 3>;
    for (var i = 0u; i < 3u; i++) {
        for (var j = 0u; j < 3u; j++) {
            // rm is column-major: rm[j][i] is row i, column j.
            m[i][j] = rm[j][i] * s[j];
        }
    }
    return mat_mul(m, transpose3(m));
}

fn tile_rect(mean2d: vec2<f32>, radius: vec2<f32>, tiles: vec2<u32>) -> vec4<u32> {
    let ts = f32(TILE_SIZE);
    let t = mean2d / ts;
    let r = radius / ts;
    let lo = min(vec2<u32>(max(floor(t - r), vec2<f32>(0.0))), tiles);
    let hi = min(vec2<u32>(max(ceil(t + r), vec2<f32>(0.0))), tiles);
    return vec4<u32>(lo, hi);
}

fn culled() -> Projected {
    return Projected(vec4<f32>(0.0), vec4<f32>(0.0), vec4<u32>(0u));
}

fn project_gaussian(view: View, mean: vec3<f32>, quat: vec4<f32>, scale: vec3<f32>, opacity: f32) -> Projected {
    var r = array<vec3<f32>, 3>(view.rot0.xyz, view.rot1.xyz, view.rot2.xyz);
    let t = vec3<f32>(view.rot0.w, view.rot1.w, view.rot2.w);
    var mc: vec3<f32>;
    for (var i = 0u; i < 3u; i++) {
        mc[i] = r[i][0] * mean[0] + r[i][1] * mean[1] + r[i][2] * mean[2] + t[i];
    }
    if (mc.z < params.near_plane || mc.z > params.far_plane) {
        return culled();
    }
    let covar = quat_scale_to_covar(quat, scale);
    var covar_c = mat_mul(mat_mul(r, covar), transpose3(r));

    let w = f32(view.size.x);
    let h = f32(view.size.y);
    let fx = view.intr.x;
    let fy = view.intr.y;
    let cx = view.intr.z;
    let cy = view.intr.w;
    let tan_fovx = 0.5 * w / fx;
    let tan_fovy = 0.5 * h / fy;
    let lim_x_pos = (w - cx) / fx + 0.3 * tan_fovx;
    let lim_x_neg = cx / fx + 0.3 * tan_fovx;
    let lim_y_pos = (h - cy) / fy + 0.3 * tan_fovy;
    let lim_y_neg = cy / fy + 0.3 * tan_fovy;
    let x = mc.x;
    let y = mc.y;
    let z = mc.z;
    let rz = 1.0 / z;
    let rz2 = rz * rz;
    let tx = z * min(lim_x_pos, max(-lim_x_neg, x * rz));
    let ty = z * min(lim_y_pos, max(-lim_y_neg, y * rz));
    var j = array<vec3<f32>, 2>(vec3<f32>(fx * rz, 0.0, -fx * tx * rz2), vec3<f32>(0.0, fy * rz, -fy * ty * rz2));
    var jc: array<vec3<f32>, 2>;
    for (var a = 0u; a < 2u; a++) {
        for (var b = 0u; b < 3u; b++) {
            jc[a][b] = j[a][0] * covar_c[0][b] + j[a][1] * covar_c[1][b] + j[a][2] * covar_c[2][b];
        }
    }
    var cov2d: array<vec2<f32>, 2>;
    for (var a = 0u; a < 2u; a++) {
        for (var b = 0u; b < 2u; b++) {
            cov2d[a][b] = jc[a][0] * j[b][0] + jc[a][1] * j[b][1] + jc[a][2] * j[b][2];
        }
    }
    let mean2d = vec2<f32>(fx * x * rz + cx, fy * y * rz + cy);

    cov2d[0][0] += params.eps2d;
    cov2d[1][1] += params.eps2d;
    let det = cov2d[0][0] * cov2d[1][1] - cov2d[0][1] * cov2d[1][0];
    if (det <= 0.0) {
        return culled();
    }
    let inv_det = 1.0 / det;
    let conic = vec3<f32>(cov2d[1][1] * inv_det, -cov2d[0][1] * inv_det, cov2d[0][0] * inv_det);

    if (opacity < ALPHA_THRESHOLD) {
        return culled();
    }
    let extend = min(3.33, sqrt(2.0 * log(opacity / ALPHA_THRESHOLD)));
    let radius_x = ceil(extend * sqrt(cov2d[0][0]));
    let radius_y = ceil(extend * sqrt(cov2d[1][1]));
    if (radius_x <= 0.0 && radius_y <= 0.0) {
        return culled();
    }
    if (mean2d.x + radius_x <= 0.0 || mean2d.x - radius_x >= w || mean2d.y + radius_y <= 0.0 || mean2d.y - radius_y >= h) {
        return culled();
    }
    // The CPU keeps integer radii (both are whole floats here) and bins no tiles for a
    // Gaussian whose radius is 0 in either axis.
    var rect = vec4<u32>(0u);
    if (radius_x > 0.0 && radius_y > 0.0) {
        rect = tile_rect(mean2d, vec2<f32>(radius_x, radius_y), view.size.zw);
    }
    return Projected(vec4<f32>(mean2d, z, opacity), vec4<f32>(conic, 0.0), rect);
}

// One thread per (view, Gaussian): x runs over Gaussians, y over the views of the batch.
@compute @workgroup_size(256)
fn project(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let v = params.view_begin + wg.y;
    let i = wg.x * WORKGROUP + li;
    if (v >= params.view_end) {
        return;
    }
    let view = views[v];
    if (i >= view.gauss.y) {
        return;
    }
    let g = view.gauss.x + i;
    let mo = means_opacity[g];
    let p = project_gaussian(view, mo.xyz, quats[g], scales[g].xyz, mo.w);
    let slot = view.gauss.z + i;
    projected[slot] = p;
    // Culled Gaussians (and those whose radius rounds to zero in one axis, as the CPU's
    // bin_tiles) get no tiles: the prefix sum of these counts compacts the visible ones.
    var count = 0u;
    if (p.rect.z > p.rect.x && p.rect.w > p.rect.y) {
        count = (p.rect.z - p.rect.x) * (p.rect.w - p.rect.y);
    }
    tile_counts[slot] = count;
}
