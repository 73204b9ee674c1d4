//! The CPU splatting renderer against gsplat 1.5.3 golden outputs (tools/gsplat_golden.py)
//! and against the closed-form profile of a single Gaussian.

mod common;

use common::gsplat_case::load;
use unitedvln::render::splat::{self, Gaussians, SplatCamera, SplatSettings};

/// Compares with gsplat; returns the number of "threshold flips": pixels off by more than
/// the tolerance because a Gaussian sits within rounding of a cut (alpha 1/255, T 1e-4,
/// a radius `ceil`), which f32 rounding order decides differently.
fn check(name: &str, max_flip_fraction: f64) {
    let case = load(name);
    let g = case.gaussians();
    let cams = case.cameras();
    let settings = case.settings();
    let (w, h, ch) = (case.u("width") as usize, case.u("height") as usize, case.u("channels") as usize);
    let (radii, means2d) = (case.a("radii"), case.a("means2d"));
    let (gold_c, gold_a, gold_d) = (case.a("render_colors"), case.a("render_alphas"), case.a("render_depths"));
    let mut flips = 0usize;
    let mut worst: f32 = 0.0;
    for (c, cam) in cams.iter().enumerate() {
        // Projection: same culling and radii, same centres.
        let proj = splat::project(&g, cam, &settings);
        for (i, p) in proj.iter().enumerate() {
            let k = c * g.len() + i;
            let (rx, ry) = (radii[2 * k] as i32, radii[2 * k + 1] as i32);
            assert!(
                (p.radius[0] - rx).abs() <= 1 && (p.radius[1] - ry).abs() <= 1,
                "{name}: camera {c} gaussian {i}: radius {:?} vs {rx},{ry}",
                p.radius
            );
            if rx > 0 {
                assert!((p.mean2d[0] - means2d[2 * k]).abs() < 1e-3 && (p.mean2d[1] - means2d[2 * k + 1]).abs() < 1e-3);
            }
        }
        let img = splat::render_view(&g, cam, &settings);
        for px in 0..w * h {
            let base = c * w * h + px;
            let mut err = (img.alpha[px] - gold_a[base]).abs();
            for k in 0..ch {
                err = err.max((img.colour[px * ch + k] - gold_c[base * ch + k]).abs());
            }
            if err > 1e-5 {
                flips += 1;
            } else {
                worst = worst.max(err);
                if gold_a[base] > 1e-3 {
                    assert!(
                        (img.depth[px] - gold_d[base]).abs() <= 1e-4 * gold_d[base].max(1.0),
                        "{name}: depth at {px}"
                    );
                }
            }
        }
    }
    let total = cams.len() * w * h;
    eprintln!("{name}: max abs error {worst:e} on {} pixels, {flips} threshold flips", total - flips);
    assert!(
        (flips as f64) <= max_flip_fraction * total as f64,
        "{name}: {flips} of {total} pixels differ by more than 1e-5"
    );
}

#[test]
fn one_gaussian_matches_gsplat() {
    check("one", 0.0);
}

#[test]
fn equal_depth_overlaps_match_gsplat() {
    check("equal_depth", 0.0);
}

#[test]
fn near_plane_and_behind_camera_match_gsplat() {
    check("near_plane", 0.0);
}

#[test]
fn random_2000_over_12_views_match_gsplat() {
    check("random_2000", 0.002);
}

#[test]
fn thirty_two_channels_match_gsplat() {
    check("features_32", 0.002);
}

/// A single isotropic Gaussian facing the camera: its image is the Gaussian of variance
/// (f s / z)² + eps2d in pixels, scaled by the opacity, out to where alpha falls below 1/255.
#[test]
fn single_isotropic_gaussian_has_the_analytic_profile() {
    let (s, z, o, f) = (0.1f32, 2.0f32, 0.7f32, 40.0f32);
    let g = Gaussians {
        means: vec![[0.0, 0.0, z]],
        quats: vec![[1.0, 0.0, 0.0, 0.0]],
        scales: vec![[s; 3]],
        opacities: vec![o],
        features: vec![1.0, 0.5, 0.25],
        channels: 3,
    };
    let cam = SplatCamera {
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation: [0.0; 3],
        fx: f,
        fy: f,
        cx: 24.0,
        cy: 24.0,
        width: 48,
        height: 48,
    };
    let settings = SplatSettings::default();
    let img = splat::render_view(&g, &cam, &settings);
    let var = (f * s / z).powi(2) + 0.3;
    let radius = (3.33f32.min((2.0 * (o * 255.0).ln()).sqrt()) * var.sqrt()).ceil();
    for i in 0..48 {
        for j in 0..48 {
            let (dx, dy) = (j as f32 + 0.5 - 24.0, i as f32 + 0.5 - 24.0);
            let mut alpha = o * (-(dx * dx + dy * dy) / (2.0 * var)).exp();
            // Outside the radius the Gaussian is not binned to far tiles, and below 1/255 it is skipped.
            if alpha < 1.0 / 255.0 {
                alpha = 0.0;
            }
            let got = img.alpha[i * 48 + j];
            if dx.abs() <= radius && dy.abs() <= radius || alpha == 0.0 {
                assert!((got - alpha).abs() < 1e-6, "pixel ({j}, {i}): {got} vs {alpha}");
            }
            assert!((img.colour[(i * 48 + j) * 3 + 1] - 0.5 * got).abs() < 1e-6);
            if got > 0.0 {
                assert!((img.depth[i * 48 + j] - z).abs() < 1e-5 * z, "expected depth of one Gaussian is its depth");
            }
        }
    }
}
