//! Procedural surface textures and Lambert shading for the embedded simulator.
//!
//! Textures are pure functions of the world position of a hit, so the same surface point
//! has the same albedo from every viewpoint: the renderers downstream can then be scored
//! against ground truth rendered at any pose.

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pattern {
    Flat,
    /// Bands across the surface's first coordinate (wallpaper).
    Stripes,
    /// A checkerboard (tiles).
    Checks,
    /// Two octaves of value noise (plaster, carpet).
    Noise,
    /// Rings perturbed by noise along the grain (parquet, furniture wood).
    Wood,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    pub pattern: Pattern,
    pub primary: [f64; 3],
    pub secondary: [f64; 3],
    /// Feature size in metres (stripe width, tile size, noise cell).
    pub period: f64,
    pub seed: u32,
}

impl Material {
    pub fn flat(colour: [f64; 3]) -> Self {
        Material { pattern: Pattern::Flat, primary: colour, secondary: colour, period: 1.0, seed: 0 }
    }

    /// Albedo at world point `p` on a face with normal `n`.
    pub fn albedo(&self, p: [f64; 3], n: [f64; 3]) -> [f64; 3] {
        let (a, b) = surface_coords(p, n);
        let s = self.period.max(1e-3);
        let w = match self.pattern {
            Pattern::Flat => 0.0,
            Pattern::Stripes => {
                if (a / s).floor().rem_euclid(2.0) == 0.0 {
                    0.0
                } else {
                    1.0
                }
            }
            Pattern::Checks => ((a / s).floor() + (b / s).floor()).rem_euclid(2.0),
            Pattern::Noise => {
                let v = 0.65 * value_noise(a / s, b / s, self.seed)
                    + 0.35 * value_noise(2.0 * a / s, 2.0 * b / s, self.seed ^ 0x9e37);
                v.clamp(0.0, 1.0)
            }
            Pattern::Wood => {
                // Rings run across `a`; the grain wanders with low-frequency noise along `b`.
                let r = a / s + 1.5 * value_noise(b / (4.0 * s), a / (8.0 * s), self.seed);
                let f = r - r.floor();
                (0.5 + 0.5 * (f * std::f64::consts::TAU).cos()).powf(3.0)
            }
        };
        let mut out = [0.0; 3];
        for c in 0..3 {
            out[c] = self.primary[c] * (1.0 - w) + self.secondary[c] * w;
        }
        out
    }
}

/// The two in-plane coordinates of an axis-aligned face (for cylinders, the dominant axis
/// of the normal decides).
fn surface_coords(p: [f64; 3], n: [f64; 3]) -> (f64, f64) {
    let (ax, ay, az) = (n[0].abs(), n[1].abs(), n[2].abs());
    if ay >= ax && ay >= az {
        (p[0], p[2])
    } else if ax >= az {
        (p[2], p[1])
    } else {
        (p[0], p[1])
    }
}

fn lattice(ix: i64, iy: i64, seed: u32) -> f64 {
    // SplitMix64 finaliser over the lattice coordinates: a stateless hash, so the texture
    // needs no tables and is the same on every thread.
    let mut z = (ix as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (seed as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

/// Smoothly interpolated lattice noise in [0, 1].
pub fn value_noise(x: f64, y: f64, seed: u32) -> f64 {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (ix, iy) = (x0 as i64, y0 as i64);
    let v00 = lattice(ix, iy, seed);
    let v10 = lattice(ix + 1, iy, seed);
    let v01 = lattice(ix, iy + 1, seed);
    let v11 = lattice(ix + 1, iy + 1, seed);
    let top = v00 + (v10 - v00) * sx;
    let bottom = v01 + (v11 - v01) * sx;
    top + (bottom - top) * sy
}

/// Lambert shading with an ambient term: albedo · (ambient + (1 − ambient)·max(0, n·l)).
pub fn shade(albedo: [f64; 3], normal: [f64; 3], light: [f64; 3], ambient: f64) -> [f64; 3] {
    let ndotl = (normal[0] * light[0] + normal[1] * light[1] + normal[2] * light[2]).max(0.0);
    let k = ambient + (1.0 - ambient) * ndotl;
    [albedo[0] * k, albedo[1] * k, albedo[2] * k]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_and_continuous() {
        for k in 0..1000 {
            let x = k as f64 * 0.0137;
            let v = value_noise(x, 0.3 * x, 7);
            assert!((0.0..=1.0).contains(&v));
            let w = value_noise(x + 1e-6, 0.3 * x, 7);
            assert!((v - w).abs() < 1e-4);
        }
    }

    #[test]
    fn patterns_differ() {
        let m = |p| Material { pattern: p, primary: [0.9; 3], secondary: [0.1; 3], period: 0.3, seed: 3 };
        let sample = |mat: Material| -> Vec<f64> {
            (0..64).map(|k| mat.albedo([k as f64 * 0.07, 1.0, 0.31 * k as f64], [0.0, 0.0, 1.0])[0]).collect()
        };
        let flat = sample(m(Pattern::Flat));
        assert!(flat.iter().all(|&v| v == 0.9));
        for p in [Pattern::Stripes, Pattern::Checks, Pattern::Noise, Pattern::Wood] {
            let s = sample(m(p));
            let (lo, hi) = s.iter().fold((1.0f64, 0.0f64), |(lo, hi), &v| (lo.min(v), hi.max(v)));
            assert!(hi - lo > 0.3, "{p:?} has no contrast");
        }
    }
}
