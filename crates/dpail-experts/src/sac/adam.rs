//! Adam over one flat parameter vector (PyTorch's update: bias-corrected moments,
//! p ← p − lr · m̂ / (√v̂ + ε)).

#[derive(Clone, Debug, PartialEq)]
pub struct Adam {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// Steps taken (the bias corrections' exponent).
    pub t: u64,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

impl Adam {
    pub fn new(len: usize, lr: f32) -> Self {
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            t: 0,
            m: vec![0.0; len],
            v: vec![0.0; len],
        }
    }

    /// One step on `params` with gradient `grad`.
    pub fn step(&mut self, params: &mut [f32], grad: &[f32]) {
        assert!(params.len() == self.m.len() && grad.len() == self.m.len());
        self.t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.t.min(i32::MAX as u64) as i32);
        let c2 = 1.0 - b2.powi(self.t.min(i32::MAX as u64) as i32);
        let step = self.lr / c1;
        let c2_sqrt = c2.sqrt();
        for (((p, &g), m), v) in params
            .iter_mut()
            .zip(grad)
            .zip(self.m.iter_mut())
            .zip(self.v.iter_mut())
        {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= step * *m / (v.sqrt() / c2_sqrt + self.eps);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Adam's first step moves every parameter by lr against its gradient's sign, whatever
    /// the gradient's size; later steps follow the moments.
    #[test]
    fn first_step_is_lr_times_sign() {
        let mut p = vec![1.0f32, -2.0, 0.5];
        let mut a = Adam::new(3, 0.1);
        a.step(&mut p, &[3.0, -1e-3, 0.0]);
        assert!((p[0] - 0.9).abs() < 1e-5 && (p[1] + 1.9).abs() < 1e-4 && p[2] == 0.5);
        // Minimises a quadratic.
        let mut x = vec![5.0f32];
        let mut a = Adam::new(1, 0.05);
        for _ in 0..2000 {
            let g = [2.0 * (x[0] - 1.0)];
            a.step(&mut x, &g);
        }
        assert!((x[0] - 1.0).abs() < 1e-2, "{}", x[0]);
    }
}
