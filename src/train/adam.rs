//! Adam with its state exposed, so that checkpoints can store it and `--resume` continues
//! exactly (candle's optimizer keeps its moments private).

use std::collections::HashMap;

use candle_core::{Result, Tensor, Var};

/// Adam (Kingma and Ba) without weight decay.
pub struct Adam {
    pub vars: Vec<(String, Var)>,
    pub first: Vec<Tensor>,
    pub second: Vec<Tensor>,
    pub step: usize,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Adam {
    pub fn new(vars: Vec<(String, Var)>, lr: f64) -> Result<Self> {
        let first = vars
            .iter()
            .map(|(_, v)| v.zeros_like())
            .collect::<Result<Vec<_>>>()?;
        let second = vars
            .iter()
            .map(|(_, v)| v.zeros_like())
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            vars,
            first,
            second,
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        })
    }

    /// One update from the gradients of `loss`.
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step += 1;
        let t = self.step as i32;
        let (c1, c2) = (1.0 - self.beta1.powi(t), 1.0 - self.beta2.powi(t));
        for (k, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let m = ((&self.first[k] * self.beta1)? + (g * (1.0 - self.beta1))?)?;
            let v = ((&self.second[k] * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?;
            let update = ((&m / c1)? / ((&v / c2)?.sqrt()? + self.eps)?)?;
            var.set(&(var.as_tensor() - (update * self.lr)?)?)?;
            self.first[k] = m;
            self.second[k] = v;
        }
        Ok(())
    }

    /// The moments as named tensors for a checkpoint (`adam.m.<var>`, `adam.v.<var>`).
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.vars.len());
        for (k, (name, _)) in self.vars.iter().enumerate() {
            out.push((format!("adam.m.{name}"), self.first[k].clone()));
            out.push((format!("adam.v.{name}"), self.second[k].clone()));
        }
        out
    }

    /// Restores the moments written by [`Adam::state_tensors`] and the step; the message
    /// names what is missing or misshapen.
    pub fn load_state(
        &mut self,
        map: &HashMap<String, Tensor>,
        step: usize,
    ) -> std::result::Result<(), String> {
        for (k, (name, var)) in self.vars.iter().enumerate() {
            for (key, slot) in [
                (format!("adam.m.{name}"), &mut self.first[k]),
                (format!("adam.v.{name}"), &mut self.second[k]),
            ] {
                let t = map
                    .get(&key)
                    .ok_or_else(|| format!("no Adam state {key}"))?;
                if t.dims() != var.dims() {
                    return Err(format!("Adam state {key} has shape {:?}", t.dims()));
                }
                *slot = t.clone();
            }
        }
        self.step = step;
        Ok(())
    }
}
