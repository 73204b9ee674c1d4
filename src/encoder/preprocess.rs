//! CLIP preprocessing exactly as OpenAI / Hugging Face's CLIPImageProcessor (PIL backend):
//! bicubic resize of the short side to 224, centre crop, /255, normalise.
//!
//! The resize reproduces Pillow's `Image.resize(..., BICUBIC)` on 8-bit RGB: separable
//! passes (horizontal, then vertical), the cubic kernel with a = −0.5 widened by the
//! downscale factor (antialiasing), coefficients normalised and quantised to 22-bit fixed
//! point, each pass rounded and clipped to u8 (Pillow's `Resample.c`).

pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_11];

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn bicubic(x: f64) -> f64 {
    let a = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * a
    } else {
        0.0
    }
}

/// Per output index: first input index and fixed-point weights (Pillow's precompute_coeffs
/// and normalize_coeffs_8bpc).
fn coefficients(in_size: usize, out_size: usize) -> Vec<(usize, Vec<i32>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    let ss = 1.0 / filterscale;
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let mut k: Vec<f64> = (xmin..xmax).map(|x| bicubic((x as f64 - center + 0.5) * ss)).collect();
            let ww: f64 = k.iter().sum();
            if ww != 0.0 {
                for v in &mut k {
                    *v /= ww;
                }
            }
            let fixed = k
                .iter()
                .map(|&v| {
                    let s = v * (1u64 << PRECISION_BITS) as f64;
                    if v < 0.0 {
                        (-0.5 + s) as i32
                    } else {
                        (0.5 + s) as i32
                    }
                })
                .collect();
            (xmin, fixed)
        })
        .collect()
}

fn clip8(v: i64) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Pillow-exact bicubic resize of an RGB u8 image (row-major H × W × 3).
pub fn resize_bicubic(img: &[u8], w: usize, h: usize, nw: usize, nh: usize) -> Vec<u8> {
    assert_eq!(img.len(), w * h * 3);
    let horizontal = if nw != w {
        let cx = coefficients(w, nw);
        let mut out = vec![0u8; nw * h * 3];
        for y in 0..h {
            for (xx, (xmin, k)) in cx.iter().enumerate() {
                for c in 0..3 {
                    let mut ss: i64 = 1 << (PRECISION_BITS - 1);
                    for (t, &kv) in k.iter().enumerate() {
                        ss += img[(y * w + xmin + t) * 3 + c] as i64 * kv as i64;
                    }
                    out[(y * nw + xx) * 3 + c] = clip8(ss);
                }
            }
        }
        out
    } else {
        img.to_vec()
    };
    if nh == h {
        return horizontal;
    }
    let cy = coefficients(h, nh);
    let mut out = vec![0u8; nw * nh * 3];
    for (yy, (ymin, k)) in cy.iter().enumerate() {
        for x in 0..nw {
            for c in 0..3 {
                let mut ss: i64 = 1 << (PRECISION_BITS - 1);
                for (t, &kv) in k.iter().enumerate() {
                    ss += horizontal[((ymin + t) * nw + x) * 3 + c] as i64 * kv as i64;
                }
                out[(yy * nw + x) * 3 + c] = clip8(ss);
            }
        }
    }
    out
}

/// Size after resizing the short side to `size` (the long side is truncated, as HF does).
pub fn short_side_size(w: usize, h: usize, size: usize) -> (usize, usize) {
    if w <= h {
        (size, (size as f64 * h as f64 / w as f64) as usize)
    } else {
        ((size as f64 * w as f64 / h as f64) as usize, size)
    }
}

/// The normalised CHW float tensor (3 × size × size) CLIP takes for an RGB u8 image.
pub fn clip_preprocess(img: &[u8], w: usize, h: usize, size: usize) -> Vec<f32> {
    let (nw, nh) = short_side_size(w, h, size);
    let resized = resize_bicubic(img, w, h, nw, nh);
    let top = ((nh - size) as f64 / 2.0) as usize;
    let left = ((nw - size) as f64 / 2.0) as usize;
    let mut out = vec![0f32; 3 * size * size];
    for c in 0..3 {
        for i in 0..size {
            for j in 0..size {
                let v = resized[((top + i) * nw + left + j) * 3 + c] as f32 / 255.0;
                out[(c * size + i) * size + j] = (v - CLIP_MEAN[c]) / CLIP_STD[c];
            }
        }
    }
    out
}
