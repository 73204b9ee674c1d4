//! A sparse, row-weighted gather-sum as a candle op with a backward: output row r =
//! Σ_e weight[e] · input[index[e]] over r's entries. It is the one op the volume renderer
//! needs that candle lacks: Eq. 9's neighbour sums, scattering samples into their ray slots
//! and summing a ray's samples all are this product with a fixed sparse matrix, and without
//! it each would materialise a (samples × K × width) tensor.

use std::sync::Arc;

use candle_core::{backend::BackendStorage, CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// A fixed sparse matrix in compressed rows: `rows × sources`, entries of row r at
/// `offsets[r]..offsets[r + 1]`.
#[derive(Debug, Clone)]
pub struct SparseRows {
    rows: usize,
    sources: usize,
    offsets: Arc<[u32]>,
    index: Arc<[u32]>,
    weight: Arc<[f64]>,
}

impl SparseRows {
    /// From compressed rows; panics on inconsistent input (an internal error: callers build
    /// these from their own sample lists).
    pub fn new(sources: usize, offsets: Vec<u32>, index: Vec<u32>, weight: Vec<f64>) -> Self {
        assert!(!offsets.is_empty() && offsets[0] == 0, "sparse rows start at offset 0");
        assert_eq!(*offsets.last().expect("non-empty") as usize, index.len());
        assert_eq!(index.len(), weight.len());
        assert!(index.iter().all(|&i| (i as usize) < sources), "sparse index out of range");
        SparseRows {
            rows: offsets.len() - 1,
            sources,
            offsets: offsets.into(),
            index: index.into(),
            weight: weight.into(),
        }
    }

    /// Rows with one entry each: output row r = weight[r] · input[index[r]].
    pub fn gather(sources: usize, index: Vec<u32>, weight: Vec<f64>) -> Self {
        let offsets = (0..=index.len() as u32).collect();
        Self::new(sources, offsets, index, weight)
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    /// This matrix applied to a (sources × width) tensor: (rows × width).
    pub fn apply(&self, input: &Tensor) -> Result<Tensor> {
        input.contiguous()?.apply_op1(self.clone())
    }

    /// The transpose (what the backward multiplies the output's gradient by).
    pub fn transposed(&self) -> SparseRows {
        let mut counts = vec![0u32; self.sources + 1];
        for &i in self.index.iter() {
            counts[i as usize + 1] += 1;
        }
        for s in 0..self.sources {
            counts[s + 1] += counts[s];
        }
        let offsets = counts.clone();
        let mut next = counts;
        let mut index = vec![0u32; self.index.len()];
        let mut weight = vec![0f64; self.index.len()];
        for r in 0..self.rows {
            for e in self.offsets[r] as usize..self.offsets[r + 1] as usize {
                let s = self.index[e] as usize;
                let at = next[s] as usize;
                index[at] = r as u32;
                weight[at] = self.weight[e];
                next[s] += 1;
            }
        }
        SparseRows {
            rows: self.sources,
            sources: self.rows,
            offsets: offsets.into(),
            index: index.into(),
            weight: weight.into(),
        }
    }

    fn run<T>(&self, input: &[T], width: usize) -> Vec<T>
    where
        T: Copy + Send + Sync + Default + std::ops::AddAssign + std::ops::Mul<Output = T> + FromF64,
    {
        let mut out = vec![T::default(); self.rows * width];
        if width == 0 {
            return out;
        }
        out.par_chunks_mut(width).enumerate().with_min_len(64).for_each(|(r, row)| {
            for e in self.offsets[r] as usize..self.offsets[r + 1] as usize {
                let w = T::from_f64(self.weight[e]);
                let src = &input[self.index[e] as usize * width..][..width];
                for (o, &x) in row.iter_mut().zip(src) {
                    *o += w * x;
                }
            }
        });
        out
    }
}

/// The weights are kept in f64 and rounded once to the tensor's type.
pub trait FromF64 {
    fn from_f64(v: f64) -> Self;
}

impl FromF64 for f32 {
    fn from_f64(v: f64) -> Self {
        v as f32
    }
}

impl FromF64 for f64 {
    fn from_f64(v: f64) -> Self {
        v
    }
}

impl CustomOp1 for SparseRows {
    fn name(&self) -> &'static str {
        "sparse-rows"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (start, end) = layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("sparse-rows: the input must be contiguous".into()))?;
        let dims = layout.dims();
        let (sources, width) = match dims {
            [s, w] => (*s, *w),
            _ => {
                return Err(candle_core::Error::Msg(format!(
                    "sparse-rows: a 2-d input is needed, got {} dims",
                    dims.len()
                )))
            }
        };
        if sources != self.sources {
            return Err(candle_core::Error::Msg(format!(
                "sparse-rows: the input has {sources} rows, the matrix has {} columns",
                self.sources
            )));
        }
        let out = match storage {
            CpuStorage::F32(v) => CpuStorage::F32(self.run(&v[start..end], width)),
            CpuStorage::F64(v) => CpuStorage::F64(self.run(&v[start..end], width)),
            other => {
                return Err(candle_core::Error::Msg(format!(
                    "sparse-rows: f32 or f64 input needed, got {}",
                    other.dtype().as_str()
                )))
            }
        };
        Ok((out, Shape::from((self.rows, width))))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad_res.contiguous()?.apply_op1_no_bwd(&self.transposed())?))
    }
}
