//! AdamW whose state a checkpoint can hold.
//!
//! The update is candle-nn's `AdamW` op for op (decoupled weight decay, bias-corrected
//! moments; tests check the bits agree), but its moments and step count are public:
//! candle-nn keeps them private, so a run resumed from its checkpoint could not continue
//! the same trajectory. Also global-norm gradient clipping as PyTorch's
//! `clip_grad_norm_` (scale by max_norm / (norm + 1e-6) when that is below 1).

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};

pub use candle_nn::ParamsAdamW;

/// One optimised tensor: its name (as in the weights file), value and moments.
pub struct AdamVar {
    pub name: String,
    pub var: Var,
    pub first_moment: Var,
    pub second_moment: Var,
}

pub struct AdamW {
    pub vars: Vec<AdamVar>,
    /// Updates done so far.
    pub step_t: usize,
    pub params: ParamsAdamW,
}

impl AdamW {
    /// Named variables, sorted by name (the order of the update and of the checkpoint).
    pub fn new(mut vars: Vec<(String, Var)>, params: ParamsAdamW) -> Result<Self> {
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let vars = vars
            .into_iter()
            .filter(|(_, v)| v.dtype().is_float())
            .map(|(name, var)| {
                let first_moment = Var::zeros(var.shape(), var.dtype(), var.device())?;
                let second_moment = Var::zeros(var.shape(), var.dtype(), var.device())?;
                Ok(AdamVar { name, var, first_moment, second_moment })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(AdamW { vars, step_t: 0, params })
    }

    /// The global L2 norm of the gradients of the optimised tensors.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut sq = 0f64;
        for v in &self.vars {
            if let Some(g) = grads.get(&v.var) {
                sq += g.sqr()?.sum_all()?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
            }
        }
        Ok(sq.sqrt())
    }

    /// One update; with `max_norm`, the gradients are clipped to that global norm first.
    /// Returns the norm before clipping.
    pub fn step(&mut self, grads: &GradStore, max_norm: Option<f64>) -> Result<f64> {
        let norm = self.grad_norm(grads)?;
        let scale = match max_norm {
            Some(m) if m / (norm + 1e-6) < 1.0 => Some(m / (norm + 1e-6)),
            _ => None,
        };
        self.step_t += 1;
        let lr = self.params.lr;
        let lr_lambda = lr * self.params.weight_decay;
        let (beta1, beta2) = (self.params.beta1, self.params.beta2);
        let scale_m = 1f64 / (1f64 - beta1.powi(self.step_t as i32));
        let scale_v = 1f64 / (1f64 - beta2.powi(self.step_t as i32));
        for v in &self.vars {
            let Some(g) = grads.get(&v.var) else { continue };
            let clipped;
            let g: &Tensor = match scale {
                Some(s) => {
                    clipped = (g * s)?;
                    &clipped
                }
                None => g,
            };
            let (theta, m, s) = (&v.var, &v.first_moment, &v.second_moment);
            let next_m = ((m.as_tensor() * beta1)? + (g * (1.0 - beta1))?)?;
            let next_v = ((s.as_tensor() * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let m_hat = (&next_m * scale_m)?;
            let v_hat = (&next_v * scale_v)?;
            let next_theta = (theta.as_tensor() * (1f64 - lr_lambda))?;
            let adjusted = (m_hat / (v_hat.sqrt()? + self.params.eps)?)?;
            let next_theta = (next_theta - (adjusted * lr)?)?;
            m.set(&next_m)?;
            s.set(&next_v)?;
            theta.set(&next_theta)?;
        }
        Ok(norm)
    }
}
