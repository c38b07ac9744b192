//! A ReLU multilayer perceptron with its parameters in one flat vector and a hand-written
//! backward pass. SAC's networks are three products of at most 256 × 256 per sample; at batch
//! 256 each product takes tens of microseconds, so a graph-building autodiff (burn's, PyTorch's)
//! spends as long dispatching as computing. Here a forward pass is three [`sgemm`] calls into
//! buffers kept between calls, and the backward five more.

use dpail_model::ops::blas::sgemm;
use rand::Rng;

/// Layer sizes `[in, h1, …, out]` and every layer's weight (in × out, row-major) then bias,
/// layer after layer, in `params`.
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    sizes: Vec<usize>,
    pub params: Vec<f32>,
}

/// What a forward pass keeps for the backward: the input and every layer's output (after the
/// ReLU for hidden layers; the last one is linear).
#[derive(Clone, Debug, Default)]
pub struct Tape {
    batch: usize,
    acts: Vec<Vec<f32>>,
    // Scratch for the backward pass: the gradient at each layer's input, kept between calls
    // so that no buffer is reallocated or zeroed per pass.
    grad: Vec<Vec<f32>>,
}

impl Tape {
    /// The network's output of the last forward pass (batch × out).
    pub fn output(&self) -> &[f32] {
        self.acts.last().map(Vec::as_slice).unwrap_or(&[])
    }
    /// The input of the last forward pass.
    pub fn input_mut(&mut self) -> &mut Vec<f32> {
        if self.acts.is_empty() {
            self.acts.push(Vec::new());
        }
        &mut self.acts[0]
    }
}

impl Mlp {
    /// PyTorch's `nn.Linear` initialisation (weights and biases uniform in ±1/√fan_in), the
    /// one the authors' SAC and the peer benchmark start from.
    pub fn new(sizes: &[usize], rng: &mut impl Rng) -> Self {
        assert!(
            sizes.len() >= 2 && sizes.iter().all(|&s| s > 0),
            "bad MLP sizes {sizes:?}"
        );
        let mut params = Vec::with_capacity(Self::count(sizes));
        for w in sizes.windows(2) {
            let bound = 1.0 / (w[0] as f32).sqrt();
            params.extend((0..w[0] * w[1] + w[1]).map(|_| rng.random_range(-bound..bound)));
        }
        Self {
            sizes: sizes.to_vec(),
            params,
        }
    }

    /// Number of parameters of an MLP with these layer sizes.
    pub fn count(sizes: &[usize]) -> usize {
        sizes.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
    }

    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }

    pub fn input_dim(&self) -> usize {
        self.sizes[0]
    }

    pub fn output_dim(&self) -> usize {
        self.sizes[self.sizes.len() - 1]
    }

    /// Rebuilds a network from stored parameters, checking the count.
    pub fn from_params(sizes: &[usize], params: Vec<f32>) -> Result<Self, String> {
        let want = Self::count(sizes);
        if params.len() != want {
            return Err(format!(
                "MLP {sizes:?} has {want} parameters, the file holds {}",
                params.len()
            ));
        }
        if params.iter().any(|p| !p.is_finite()) {
            return Err(format!("MLP {sizes:?}: a parameter is not finite"));
        }
        Ok(Self {
            sizes: sizes.to_vec(),
            params,
        })
    }

    /// (weight offset, bias offset) of layer `l`.
    fn offsets(&self, l: usize) -> (usize, usize) {
        let start: usize = self.sizes[..=l]
            .windows(2)
            .map(|w| w[0] * w[1] + w[1])
            .sum();
        (start, start + self.sizes[l] * self.sizes[l + 1])
    }

    /// Runs the network on `tape`'s input (batch × in, set through [`Tape::input_mut`]),
    /// keeping every layer's output on the tape.
    pub fn forward(&self, tape: &mut Tape, batch: usize) {
        let layers = self.sizes.len() - 1;
        assert_eq!(
            tape.acts.first().map_or(0, Vec::len),
            batch * self.sizes[0],
            "MLP input is not batch × {}",
            self.sizes[0]
        );
        tape.batch = batch;
        tape.acts.resize_with(layers + 1, Vec::new);
        for l in 0..layers {
            let (n_in, n_out) = (self.sizes[l], self.sizes[l + 1]);
            let (w, b) = self.offsets(l);
            let (done, rest) = tape.acts.split_at_mut(l + 1);
            let (x, y) = (&done[l], &mut rest[0]);
            y.resize(batch * n_out, 0.0);
            sgemm(
                x,
                false,
                &self.params[w..b],
                false,
                y,
                [batch, n_in, n_out],
                0.0,
            );
            // Bias and ReLU in one pass over the product.
            let bias = &self.params[b..b + n_out];
            let hidden = l + 1 < layers;
            for row in y.chunks_exact_mut(n_out) {
                for (v, &c) in row.iter_mut().zip(bias) {
                    let z = *v + c;
                    *v = if hidden { z.max(0.0) } else { z };
                }
            }
        }
    }

    /// Back-propagates `g_out` (∂L/∂output, batch × out) through the last forward pass on
    /// `tape`. Adds ∂L/∂θ into `grads` when given (same layout as `params`; the caller zeroes
    /// it), and writes ∂L/∂input (batch × in) into `g_in` when given.
    pub fn backward(
        &self,
        tape: &mut Tape,
        g_out: &[f32],
        grads: Option<&mut [f32]>,
        g_in: Option<&mut Vec<f32>>,
    ) {
        self.backward_with(tape, g_out, grads, g_in, false);
    }

    /// [`Self::backward`], with each layer's weight gradient and input gradient (independent
    /// products of the same output gradient) side by side on rayon's pool when `parallel`.
    /// Every product is the same either way, so the results are bit-identical.
    pub fn backward_with(
        &self,
        tape: &mut Tape,
        g_out: &[f32],
        mut grads: Option<&mut [f32]>,
        g_in: Option<&mut Vec<f32>>,
        parallel: bool,
    ) {
        let layers = self.sizes.len() - 1;
        let batch = tape.batch;
        assert_eq!(
            g_out.len(),
            batch * self.output_dim(),
            "output gradient size"
        );
        assert_eq!(tape.acts.len(), layers + 1, "backward before forward");
        if let Some(g) = grads.as_deref() {
            assert_eq!(g.len(), self.params.len(), "gradient buffer size");
        }
        // grad[l] holds ∂L/∂(input of layer l); grad[layers] is ∂L/∂output.
        let mut g = std::mem::take(&mut tape.grad);
        g.resize_with(layers + 1, Vec::new);
        g[layers].clear();
        g[layers].extend_from_slice(g_out);
        let want_g_in = g_in.is_some();
        for l in (0..layers).rev() {
            let (n_in, n_out) = (self.sizes[l], self.sizes[l + 1]);
            let (w, b) = self.offsets(l);
            let x = &tape.acts[l];
            let (below, above) = g.split_at_mut(l + 1);
            let cur = &above[0];
            // ∂W = xᵀ·g, ∂b = Σ_rows g.
            let weight_grad = |gp: &mut [f32]| {
                sgemm(
                    x,
                    true,
                    cur,
                    false,
                    &mut gp[w..b],
                    [n_in, batch, n_out],
                    1.0,
                );
                let gb = &mut gp[b..b + n_out];
                for row in cur.chunks_exact(n_out) {
                    gb.iter_mut().zip(row).for_each(|(s, v)| *s += v);
                }
            };
            // ∂x = g·Wᵀ, then through the previous layer's ReLU (x > 0 where it passed).
            let input_grad = |next: &mut Vec<f32>| {
                next.resize(batch * n_in, 0.0);
                sgemm(
                    cur,
                    false,
                    &self.params[w..b],
                    true,
                    next,
                    [batch, n_out, n_in],
                    0.0,
                );
                if l > 0 {
                    next.iter_mut()
                        .zip(x)
                        .for_each(|(g, &a)| *g = if a > 0.0 { *g } else { 0.0 });
                }
            };
            let next = (l > 0 || want_g_in).then_some(&mut below[l]);
            match (grads.as_deref_mut(), next) {
                (Some(gp), Some(next)) if parallel => {
                    rayon::join(|| weight_grad(gp), || input_grad(next));
                }
                (gp, next) => {
                    if let Some(gp) = gp {
                        weight_grad(gp);
                    }
                    if let Some(next) = next {
                        input_grad(next);
                    }
                }
            }
        }
        if let Some(g_in) = g_in {
            g_in.clear();
            g_in.extend_from_slice(&g[0]);
        }
        tape.grad = g;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn loss(net: &Mlp, x: &[f32], batch: usize, w: &[f32]) -> f64 {
        let mut tape = Tape::default();
        *tape.input_mut() = x.to_vec();
        net.forward(&mut tape, batch);
        tape.output()
            .iter()
            .zip(w)
            .map(|(o, w)| (o * w) as f64)
            .sum()
    }

    /// The hand-written backward against central finite differences, for parameters and input.
    #[test]
    fn backward_matches_finite_differences() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let net = Mlp::new(&[5, 7, 6, 3], &mut rng);
        let batch = 4;
        let x: Vec<f32> = (0..batch * 5)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let w: Vec<f32> = (0..batch * 3)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let mut tape = Tape::default();
        *tape.input_mut() = x.clone();
        net.forward(&mut tape, batch);
        let mut grads = vec![0f32; net.params.len()];
        let mut g_in = Vec::new();
        net.backward(&mut tape, &w, Some(&mut grads), Some(&mut g_in));
        let h = 1e-2f32;
        for i in (0..net.params.len()).step_by(7) {
            let (mut p, mut m) = (net.clone(), net.clone());
            p.params[i] += h;
            m.params[i] -= h;
            let fd = (loss(&p, &x, batch, &w) - loss(&m, &x, batch, &w)) / (2.0 * h as f64);
            assert!(
                (fd - grads[i] as f64).abs() < 2e-3,
                "param {i}: fd {fd} vs {}",
                grads[i]
            );
        }
        for i in 0..x.len() {
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp[i] += h;
            xm[i] -= h;
            let fd = (loss(&net, &xp, batch, &w) - loss(&net, &xm, batch, &w)) / (2.0 * h as f64);
            assert!(
                (fd - g_in[i] as f64).abs() < 2e-3,
                "input {i}: fd {fd} vs {}",
                g_in[i]
            );
        }
    }
}
