//! A ReLU multilayer perceptron with its parameters in one flat vector and a hand-written
//! backward pass. SAC's networks are three products of at most 256 × 256 per sample; at batch
//! 256 each product takes tens of microseconds, so a graph-building autodiff (burn's, PyTorch's)
//! spends as long dispatching as computing. Here a forward pass is three [`sgemm`] calls into
//! buffers kept between calls, and the backward five more.

use dpail_model::ops::blas::sgemm;
use rand::Rng;

/// Layer sizes `[in, h1, …, out]` and every layer's weight (in × out, row-major) then bias,
/// layer after layer, in `params`. With `norm`, every hidden layer normalises its
/// pre-activations over its units (LayerNorm, ε = 1e-5) and applies a per-unit gain and shift,
/// stored after that layer's bias, before the ReLU: what RLPD (Ball et al. 2023) puts in its
/// critics to keep their values bounded on actions the data never shows.
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    sizes: Vec<usize>,
    norm: bool,
    pub params: Vec<f32>,
}

const NORM_EPS: f32 = 1e-5;

/// Whether layer `l` of `layers` carries a norm: every hidden layer of a normed network.
fn normed_layer(norm: bool, layers: usize, l: usize) -> bool {
    norm && l + 1 < layers
}

/// What a forward pass keeps for the backward: the input and every layer's output (after the
/// ReLU for hidden layers; the last one is linear).
#[derive(Clone, Debug, Default)]
pub struct Tape {
    batch: usize,
    acts: Vec<Vec<f32>>,
    // Normed hidden layers: the normalised pre-activations x̂ (batch × out) and each row's
    // 1/σ, per layer (empty for layers without a norm).
    normed: Vec<Vec<f32>>,
    inv_std: Vec<Vec<f32>>,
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
        Self::with_norm(sizes, false, rng)
    }

    /// [`Self::new`], with LayerNorm in the hidden layers when `norm` (gains 1, shifts 0).
    pub fn with_norm(sizes: &[usize], norm: bool, rng: &mut impl Rng) -> Self {
        assert!(
            sizes.len() >= 2 && sizes.iter().all(|&s| s > 0),
            "bad MLP sizes {sizes:?}"
        );
        let layers = sizes.len() - 1;
        let mut params = Vec::with_capacity(Self::count_with(sizes, norm));
        for (l, w) in sizes.windows(2).enumerate() {
            let bound = 1.0 / (w[0] as f32).sqrt();
            params.extend((0..w[0] * w[1] + w[1]).map(|_| rng.random_range(-bound..bound)));
            if normed_layer(norm, layers, l) {
                params.extend(std::iter::repeat_n(1.0, w[1]));
                params.extend(std::iter::repeat_n(0.0, w[1]));
            }
        }
        Self {
            sizes: sizes.to_vec(),
            norm,
            params,
        }
    }

    /// Number of parameters of an MLP with these layer sizes.
    pub fn count(sizes: &[usize]) -> usize {
        Self::count_with(sizes, false)
    }

    /// [`Self::count`] with or without LayerNorm's gains and shifts.
    pub fn count_with(sizes: &[usize], norm: bool) -> usize {
        Self::layer_counts(sizes, norm, usize::MAX).sum()
    }

    fn layer_counts(sizes: &[usize], norm: bool, upto: usize) -> impl Iterator<Item = usize> + '_ {
        let layers = sizes.len().saturating_sub(1);
        sizes.windows(2).take(upto).enumerate().map(move |(l, w)| {
            w[0] * w[1]
                + w[1]
                + if normed_layer(norm, layers, l) {
                    2 * w[1]
                } else {
                    0
                }
        })
    }

    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }

    /// Whether the hidden layers carry LayerNorm.
    pub fn norm(&self) -> bool {
        self.norm
    }

    /// The same network shape with other parameters (a checkpoint's), checking the count.
    pub fn reloaded(&self, params: Vec<f32>) -> Result<Self, String> {
        Self::from_params_with(&self.sizes, self.norm, params)
    }

    pub fn input_dim(&self) -> usize {
        self.sizes[0]
    }

    pub fn output_dim(&self) -> usize {
        self.sizes[self.sizes.len() - 1]
    }

    /// Rebuilds a network from stored parameters, checking the count.
    pub fn from_params(sizes: &[usize], params: Vec<f32>) -> Result<Self, String> {
        Self::from_params_with(sizes, false, params)
    }

    /// [`Self::from_params`] for a network with or without LayerNorm.
    pub fn from_params_with(sizes: &[usize], norm: bool, params: Vec<f32>) -> Result<Self, String> {
        let want = Self::count_with(sizes, norm);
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
            norm,
            params,
        })
    }

    /// (weight offset, bias offset) of layer `l`; its norm's gains follow the bias.
    fn offsets(&self, l: usize) -> (usize, usize) {
        let start: usize = Self::layer_counts(&self.sizes, self.norm, l).sum();
        (start, start + self.sizes[l] * self.sizes[l + 1])
    }

    fn normed(&self, l: usize) -> bool {
        normed_layer(self.norm, self.sizes.len() - 1, l)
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
        tape.normed.resize_with(layers, Vec::new);
        tape.inv_std.resize_with(layers, Vec::new);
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
            if self.normed(l) {
                let (gain, shift) = (
                    &self.params[b + n_out..b + 2 * n_out],
                    &self.params[b + 2 * n_out..b + 3 * n_out],
                );
                let (xh, inv) = (&mut tape.normed[l], &mut tape.inv_std[l]);
                xh.resize(batch * n_out, 0.0);
                inv.resize(batch, 0.0);
                for ((row, xr), is) in y
                    .chunks_exact_mut(n_out)
                    .zip(xh.chunks_exact_mut(n_out))
                    .zip(inv.iter_mut())
                {
                    row.iter_mut().zip(bias).for_each(|(v, &c)| *v += c);
                    let mean = row.iter().sum::<f32>() / n_out as f32;
                    let var =
                        row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n_out as f32;
                    *is = 1.0 / (var + NORM_EPS).sqrt();
                    for (((v, xv), &g), &s) in row.iter_mut().zip(xr).zip(gain).zip(shift) {
                        *xv = (*v - mean) * *is;
                        *v = (g * *xv + s).max(0.0);
                    }
                }
                continue;
            }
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
            if self.normed(l) {
                // above[0] is ∂L/∂(γ·x̂ + β); the gains' and shifts' gradients, then ∂L/∂z
                // through the normalisation, in place.
                let (xh, inv) = (&tape.normed[l], &tape.inv_std[l]);
                let gain = &self.params[b + n_out..b + 2 * n_out];
                if let Some(gp) = grads.as_deref_mut() {
                    let (gg, gs) = gp[b + n_out..b + 3 * n_out].split_at_mut(n_out);
                    for (row, xr) in above[0].chunks_exact(n_out).zip(xh.chunks_exact(n_out)) {
                        for (((a, c), &d), &xv) in gg.iter_mut().zip(gs.iter_mut()).zip(row).zip(xr)
                        {
                            *a += d * xv;
                            *c += d;
                        }
                    }
                }
                for ((row, xr), &is) in above[0]
                    .chunks_exact_mut(n_out)
                    .zip(xh.chunks_exact(n_out))
                    .zip(inv)
                {
                    row.iter_mut().zip(gain).for_each(|(d, &gv)| *d *= gv);
                    let m1 = row.iter().sum::<f32>() / n_out as f32;
                    let m2 = row.iter().zip(xr).map(|(d, x)| d * x).sum::<f32>() / n_out as f32;
                    for (d, &xv) in row.iter_mut().zip(xr) {
                        *d = is * (*d - m1 - xv * m2);
                    }
                }
            }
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
        check_backward(false);
    }

    /// The same with LayerNorm in the hidden layers (gains and shifts moved off 1 and 0 so
    /// that their gradients are tested at a general point).
    #[test]
    fn normed_backward_matches_finite_differences() {
        check_backward(true);
    }

    /// A normed hidden layer's pre-activations have mean 0 and variance 1 over the units of
    /// each row whatever the input's scale, so scaling the input barely moves the output.
    #[test]
    fn layer_norm_normalises_each_row() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let net = Mlp::with_norm(&[4, 16, 1], true, &mut rng);
        assert_eq!(net.params.len(), Mlp::count(&[4, 16, 1]) + 32);
        let x: Vec<f32> = (0..12).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut tape = Tape::default();
        *tape.input_mut() = x.clone();
        net.forward(&mut tape, 3);
        for row in tape.normed[0].chunks_exact(16) {
            let mean = row.iter().sum::<f32>() / 16.0;
            let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / 16.0;
            assert!(
                mean.abs() < 1e-5 && (var - 1.0).abs() < 1e-3,
                "{mean} {var}"
            );
        }
        let out = tape.output().to_vec();
        // Without biases the layer is scale-free; with them, a 100× input is dominated by the
        // product, so compare against a plain MLP's change instead.
        *tape.input_mut() = x.iter().map(|v| v * 100.0).collect();
        net.forward(&mut tape, 3);
        let plain = Mlp::from_params(&[4, 16, 1], {
            let mut p = Vec::new();
            let (w, b) = net.offsets(0);
            p.extend_from_slice(&net.params[w..b + 16]);
            let (w1, _) = net.offsets(1);
            p.extend_from_slice(&net.params[w1..]);
            p
        })
        .unwrap();
        let mut t2 = Tape::default();
        *t2.input_mut() = x.clone();
        plain.forward(&mut t2, 3);
        let small = t2.output().to_vec();
        *t2.input_mut() = x.iter().map(|v| v * 100.0).collect();
        plain.forward(&mut t2, 3);
        let normed_change: f32 = out
            .iter()
            .zip(tape.output())
            .map(|(a, b)| (a - b).abs())
            .sum();
        let plain_change: f32 = small
            .iter()
            .zip(t2.output())
            .map(|(a, b)| (a - b).abs())
            .sum();
        assert!(
            normed_change * 10.0 < plain_change,
            "{normed_change} vs {plain_change}"
        );
        // A checkpoint's parameters come back into the same normed shape.
        let again = net.reloaded(net.params.clone()).unwrap();
        assert!(again.norm() && again == net);
        assert!(net.reloaded(vec![0.0; 3]).is_err());
    }

    fn check_backward(norm: bool) {
        // Central differences at h = 1e-2 in f32: round-off near 1e-3, and a second-order
        // error that grows with the gradient through the normalisation's curvature.
        let tol = |g: f32| 2e-3 * (1.0 + g.abs() as f64);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut net = Mlp::with_norm(&[5, 7, 6, 3], norm, &mut rng);
        if norm {
            for l in 0..2 {
                let (_, b) = net.offsets(l);
                let n = net.sizes[l + 1];
                for v in &mut net.params[b + n..b + 3 * n] {
                    *v += rng.random_range(-0.5..0.5);
                }
            }
        }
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
                (fd - grads[i] as f64).abs() < tol(grads[i]),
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
                (fd - g_in[i] as f64).abs() < tol(g_in[i]),
                "input {i}: fd {fd} vs {}",
                g_in[i]
            );
        }
    }
}
