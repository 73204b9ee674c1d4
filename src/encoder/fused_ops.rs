//! Fused CPU ops of the CLIP vision tower's inference forward ([`super::vision_tower`]).
//!
//! Each op is one pass over memory where candle-transformers' layer makes several, and the
//! matrix products add their bias (and residual) inside gemm's accumulation instead of
//! zeroing the output and adding in separate passes, the way PyTorch's `addmm` does.
//!
//! Results do not depend on the thread count: the element-wise passes work per row or
//! element with sums in 16 fixed lanes, attention works per image, and gemm shares out
//! output tiles between threads without changing its blocking of the inner dimension. The
//! element-wise loops give the same bits whichever instruction set they are compiled for
//! (Rust never contracts `a * b + c` into a fused multiply-add); gemm's products do not:
//! it picks its kernels and blocking from the CPU, so bits can differ across CPU models.

use candle_core::{CpuStorage, Layout, Shape};
use rayon::prelude::*;

/// Rows per rayon task in the element-wise passes (results do not depend on it).
const ROWS_PER_TASK: usize = 16;

/// Lanes of the fixed-order sums and maxima (one AVX-512 register, four SSE ones).
const LANES: usize = 16;

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => candle_core::bail!("{op}: wants a contiguous f32 tensor"),
    }
}

fn f32_slice_mut<'a>(s: &'a mut CpuStorage, l: &Layout, op: &str) -> candle_core::Result<&'a mut [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&mut v[a..b]),
        _ => candle_core::bail!("{op}: wants a contiguous f32 tensor"),
    }
}

/// Runs `$body` (a block that uses only its arguments and `#[inline(always)]` helpers)
/// compiled for AVX-512 or AVX2 when the CPU has them, else for the baseline. The
/// arithmetic is the same in each: only the vector width changes, not the bits.
macro_rules! with_best_isa {
    (($($arg:ident : $ty:ty),*), $body:block) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f")]
            unsafe fn avx512($($arg: $ty),*) $body
            #[target_feature(enable = "avx2")]
            unsafe fn avx2($($arg: $ty),*) $body
            fn baseline($($arg: $ty),*) $body
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has the features the function was compiled for.
                unsafe { avx512($($arg),*) }
            } else if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: as above.
                unsafe { avx2($($arg),*) }
            } else {
                baseline($($arg),*)
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            fn baseline($($arg: $ty),*) $body
            baseline($($arg),*)
        }
    }};
}

/// e^x for the softmax and the sigmoid: Cephes' `expf` (range reduction by ln 2 in two
/// parts, a degree-6 polynomial, 2ⁿ from the exponent bits), within 2 ulp of the exact
/// value on [-86.6, 88.7]; below that it returns e^-86.64 ≈ 2.4e-38 (never a denormal),
/// above it +inf. Written branch-free so that loops over it vectorise, which calls to
/// libm's `expf` do not (candle's softmax and sigmoid spend most of their time in them).
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-86.64, 88.8);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5; // Cephes: 5.0000001201e-1, which is 0.5 in f32
    let y = p * (r * r) + r + 1.0;
    // n ∈ [-125, 128]: scale by 2ⁿ⁻¹ (a normal float, biased exponent n + 126 ∈ [1, 254])
    // and then by 2, so that e^88.5 = 2¹²⁸ · 0.8 stays finite. Adding 2²³ puts the biased
    // exponent in the low mantissa bits: a float-to-int conversion without `as`, whose
    // saturation rules would keep the loop from vectorising.
    let biased = (n + (126.0 + 8_388_608.0)).to_bits() & 0x7f_ffff;
    f32::from_bits(biased << 23) * y * 2.0
}

#[inline(always)]
fn row_max(row: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (l, v) in lanes.iter_mut().zip(c) {
            *l = l.max(*v);
        }
    }
    let m = lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    chunks.remainder().iter().copied().fold(m, f32::max)
}

#[inline(always)]
fn softmax_row(row: &mut [f32]) {
    let max = row_max(row);
    for v in row.iter_mut() {
        *v = exp(*v - max);
    }
    let inv = 1.0 / lane_sum(row, |v| v);
    for v in row.iter_mut() {
        *v *= inv;
    }
}

/// Σ f(v) over a row in [`LANES`] fixed lanes, then the remainder.
#[inline(always)]
fn lane_sum(row: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut lanes = [0f32; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (l, v) in lanes.iter_mut().zip(c) {
            *l += f(*v);
        }
    }
    lanes.iter().sum::<f32>() + chunks.remainder().iter().map(|v| f(*v)).sum::<f32>()
}

/// Layer norm over the last dimension: `(x - mean) / sqrt(var + eps) · gamma + beta`, with
/// the variance from a second pass over the row (as PyTorch; candle's layer norm uses
/// E[x²] - mean², which loses digits when the mean is large).
pub struct LayerNormRows<'a> {
    pub gamma: &'a [f32],
    pub beta: &'a [f32],
    pub eps: f32,
}

impl candle_core::CustomOp1 for LayerNormRows<'_> {
    fn name(&self) -> &'static str {
        "layer-norm-rows"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, self.name())?;
        let n = self.gamma.len();
        if n == 0 || self.beta.len() != n || l.dims().last() != Some(&n) {
            candle_core::bail!(
                "{}: rows of {} values do not match a norm of {n}",
                self.name(),
                l.dims().last().copied().unwrap_or(0)
            );
        }
        let mut out = vec![0f32; x.len()];
        let (gamma, beta, eps) = (self.gamma, self.beta, self.eps);
        out.par_chunks_mut(n * ROWS_PER_TASK).zip(x.par_chunks(n * ROWS_PER_TASK)).for_each(|(out, x)| {
            with_best_isa!((out: &mut [f32], x: &[f32], gamma: &[f32], beta: &[f32], eps: f32), {
                let n = gamma.len();
                for (dst, src) in out.chunks_mut(n).zip(x.chunks(n)) {
                    let mean = lane_sum(src, |v| v) / n as f32;
                    let var = lane_sum(src, |v| (v - mean) * (v - mean)) / n as f32;
                    let inv = 1.0 / (var + eps).sqrt();
                    for (((d, v), g), b) in dst.iter_mut().zip(src).zip(gamma).zip(beta) {
                        *d = (v - mean) * inv * g + b;
                    }
                }
            })
        });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// `x = x · sigmoid(1.702 x)` (quick-GELU) in place, sigmoid as `1 / (1 + e^-z)`.
pub struct QuickGelu;

impl candle_core::InplaceOp1 for QuickGelu {
    fn name(&self) -> &'static str {
        "quick-gelu"
    }

    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> candle_core::Result<()> {
        let x = f32_slice_mut(s, l, self.name())?;
        x.par_chunks_mut(4096).for_each(|chunk| {
            with_best_isa!((chunk: &mut [f32]), {
                for v in chunk.iter_mut() {
                    *v = *v * (1.0 / (1.0 + exp(-(*v * 1.702))));
                }
            })
        });
        Ok(())
    }
}

/// dst (m × n, row-major) += x (m × k, row-major) · w, w being (k × n) row-major (the
/// layer's weight transposed once at load: gemm then skips a packing pass per call), with
/// gemm's threads taken from the current rayon pool.
fn accumulate_product(dst: &mut [f32], x: &[f32], w: &[f32], m: usize, k: usize, n: usize) {
    assert!(dst.len() == m * n && x.len() == m * k && w.len() == k * n);
    let threads = rayon::current_num_threads();
    let parallelism = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: the assert above bounds every access: dst is m × n with row stride n, x is
    // m × k with row stride k, w is k × n with row stride n; all column strides are 1.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            true,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        )
    }
}

/// (m, k) · (k, n) + bias → (m, n): the output starts as the bias rows (instead of zeros)
/// and gemm accumulates the product onto it.
pub struct ProductPlusBias<'a> {
    pub bias: &'a [f32],
}

impl candle_core::CustomOp2 for ProductPlusBias<'_> {
    fn name(&self) -> &'static str {
        "product-plus-bias"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, w) = (f32_slice(xs, xl, self.name())?, f32_slice(ws, wl, self.name())?);
        let ((m, k), (k2, n)) = (xl.shape().dims2()?, wl.shape().dims2()?);
        if k != k2 || self.bias.len() != n {
            candle_core::bail!("{}: ({m}, {k}) · ({k2}, {n}) + bias of {}", self.name(), self.bias.len());
        }
        let mut dst = Vec::with_capacity(m * n);
        for _ in 0..m {
            dst.extend_from_slice(self.bias);
        }
        accumulate_product(&mut dst, x, w, m, k, n);
        Ok((CpuStorage::F32(dst), (m, n).into()))
    }
}

/// x += h · w + bias (w: (k, n)), in place on the residual stream x (m, n): the bias is added to x
/// first, then gemm accumulates the product onto it.
pub struct AddProductAndBias<'a> {
    pub bias: &'a [f32],
}

impl candle_core::InplaceOp3 for AddProductAndBias<'_> {
    fn name(&self) -> &'static str {
        "add-product-and-bias"
    }

    fn cpu_fwd(
        &self,
        s: &mut CpuStorage,
        l: &Layout,
        hs: &CpuStorage,
        hl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> candle_core::Result<()> {
        let (h, w) = (f32_slice(hs, hl, self.name())?, f32_slice(ws, wl, self.name())?);
        let ((m, k), (k2, n), (m2, n2)) = (hl.shape().dims2()?, wl.shape().dims2()?, l.shape().dims2()?);
        if k != k2 || m != m2 || n != n2 || self.bias.len() != n {
            candle_core::bail!("{}: ({m2}, {n2}) += ({m}, {k}) · ({k2}, {n})", self.name());
        }
        if n == 0 {
            candle_core::bail!("{}: empty rows", self.name());
        }
        let x = f32_slice_mut(s, l, self.name())?;
        let bias = self.bias;
        x.par_chunks_mut(n * ROWS_PER_TASK).for_each(|rows| {
            for row in rows.chunks_mut(n) {
                for (v, b) in row.iter_mut().zip(bias) {
                    *v += b;
                }
            }
        });
        accumulate_product(x, h, w, m, k, n);
        Ok(())
    }
}

/// Multi-head self-attention from the (B·T, 3·D) q|k|v rows (biases already added) to the
/// (B·T, D) merged heads, `softmax(scale · q kᵀ) v` per image and head. gemm reads q, k and
/// v in place (strided) and writes each head's output into its columns, so the heads are
/// never split or merged by copies and one head's scores (T × T) stay in cache between the
/// two products. candle-transformers scales q before the product; scaling the product is
/// the same up to rounding.
pub struct SelfAttention {
    pub tokens: usize,
    pub heads: usize,
    pub scale: f32,
}

impl candle_core::CustomOp1 for SelfAttention {
    fn name(&self) -> &'static str {
        "self-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (t, h) = (self.tokens, self.heads);
        let qkv = f32_slice(s, l, self.name())?;
        let (rows, d3) = l.shape().dims2()?;
        if t == 0 || h == 0 || d3 == 0 || d3 % (3 * h) != 0 || rows % t != 0 {
            candle_core::bail!("{}: ({rows}, {d3}) rows are not images of {t} tokens and {h} heads", self.name());
        }
        let (d, hd) = (d3 / 3, d3 / 3 / h);
        let mut out = vec![0f32; rows * d];
        // One task per image: its T output rows are contiguous.
        out.par_chunks_mut(t * d).zip(qkv.par_chunks(t * d3)).for_each(|(out, qkv)| {
            let mut scores = vec![0f32; t * t];
            for head in 0..h {
                let (q, k, v) = (&qkv[head * hd..], &qkv[d + head * hd..], &qkv[2 * d + head * hd..]);
                // SAFETY: q, k and v are T rows of hd values with row stride 3·D inside this
                // image's (T, 3·D) block; scores is T × T; the output is T rows of hd values
                // with row stride D inside this image's (T, D) block.
                unsafe {
                    // scores (T × T) = scale · q (T × hd) · kᵀ (hd × T)
                    gemm::gemm(
                        t,
                        t,
                        hd,
                        scores.as_mut_ptr(),
                        1,
                        t as isize,
                        false,
                        q.as_ptr(),
                        1,
                        d3 as isize,
                        k.as_ptr(),
                        d3 as isize,
                        1,
                        0.0,
                        self.scale,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
                let rows = scores.as_mut_slice();
                with_best_isa!((rows: &mut [f32], t: usize), {
                    for row in rows.chunks_mut(t) {
                        softmax_row(row);
                    }
                });
                // SAFETY: as above.
                unsafe {
                    // out[:, head] (T × hd) = scores (T × T) · v (T × hd)
                    gemm::gemm(
                        t,
                        hd,
                        t,
                        out[head * hd..].as_mut_ptr(),
                        1,
                        d as isize,
                        false,
                        scores.as_ptr(),
                        1,
                        t as isize,
                        v.as_ptr(),
                        1,
                        d3 as isize,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
            }
        });
        Ok((CpuStorage::F32(out), (rows, d).into()))
    }
}
