//! Render-quality metrics on images in [0, 1], row-major H × W × C.
//!
//! SSIM follows the 3DGS code (`utils/loss_utils.py`): an 11×11 Gaussian window with
//! σ = 1.5, per channel, zero padding of 5 pixels at the borders (PyTorch's
//! `conv2d(padding=5)`), C1 = 0.01², C2 = 0.03², averaged over every pixel and channel.

/// Mean squared error.
pub fn mse(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(&x, &y)| ((x - y) as f64).powi(2)).sum::<f64>() / a.len() as f64
}

/// Peak signal-to-noise ratio for a peak of 1; +∞ for identical images.
pub fn psnr(a: &[f32], b: &[f32]) -> f64 {
    let m = mse(a, b);
    if m == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (1.0 / m).log10()
    }
}

/// Mean absolute error.
pub fn l1(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(&x, &y)| ((x - y) as f64).abs()).sum::<f64>() / a.len() as f64
}

const WINDOW: usize = 11;
const SIGMA: f64 = 1.5;

fn gaussian_window() -> [f64; WINDOW] {
    let mut w = [0.0; WINDOW];
    let c = (WINDOW / 2) as f64;
    for (i, v) in w.iter_mut().enumerate() {
        *v = (-((i as f64 - c).powi(2)) / (2.0 * SIGMA * SIGMA)).exp();
    }
    let s: f64 = w.iter().sum();
    w.map(|v| v / s)
}

/// Separable zero-padded "same" filtering of one H × W plane.
fn blur(plane: &[f64], w: usize, h: usize, k: &[f64; WINDOW]) -> Vec<f64> {
    let r = (WINDOW / 2) as isize;
    let mut tmp = vec![0.0; w * h];
    for i in 0..h {
        for j in 0..w {
            let mut acc = 0.0;
            for (t, &kv) in k.iter().enumerate() {
                let jj = j as isize + t as isize - r;
                if jj >= 0 && (jj as usize) < w {
                    acc += kv * plane[i * w + jj as usize];
                }
            }
            tmp[i * w + j] = acc;
        }
    }
    let mut out = vec![0.0; w * h];
    for i in 0..h {
        for j in 0..w {
            let mut acc = 0.0;
            for (t, &kv) in k.iter().enumerate() {
                let ii = i as isize + t as isize - r;
                if ii >= 0 && (ii as usize) < h {
                    acc += kv * tmp[ii as usize * w + j];
                }
            }
            out[i * w + j] = acc;
        }
    }
    out
}

/// Structural similarity of two H × W × C images; 1 for identical images.
pub fn ssim(a: &[f32], b: &[f32], width: usize, height: usize, channels: usize) -> f64 {
    assert_eq!(a.len(), width * height * channels);
    assert_eq!(b.len(), a.len());
    let k = gaussian_window();
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let n = width * height;
    let mut total = 0.0;
    for c in 0..channels {
        let x: Vec<f64> = (0..n).map(|p| a[p * channels + c] as f64).collect();
        let y: Vec<f64> = (0..n).map(|p| b[p * channels + c] as f64).collect();
        let xx: Vec<f64> = x.iter().map(|v| v * v).collect();
        let yy: Vec<f64> = y.iter().map(|v| v * v).collect();
        let xy: Vec<f64> = x.iter().zip(&y).map(|(u, v)| u * v).collect();
        let (mx, my) = (blur(&x, width, height, &k), blur(&y, width, height, &k));
        let (sxx, syy, sxy) =
            (blur(&xx, width, height, &k), blur(&yy, width, height, &k), blur(&xy, width, height, &k));
        for p in 0..n {
            let (m1, m2) = (mx[p], my[p]);
            let (s1, s2, s12) = (sxx[p] - m1 * m1, syy[p] - m2 * m2, sxy[p] - m1 * m2);
            total += ((2.0 * m1 * m2 + c1) * (2.0 * s12 + c2)) / ((m1 * m1 + m2 * m2 + c1) * (s1 + s2 + c2));
        }
    }
    total / (n * channels) as f64
}

/// Fraction of pixels with alpha above 0.5.
pub fn coverage(alpha: &[f32]) -> f64 {
    alpha.iter().filter(|&&a| a > 0.5).count() as f64 / alpha.len().max(1) as f64
}
