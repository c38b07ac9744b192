//! Diffuser's temporal U-Net ε_θ(τ^i, i) over a window of H transitions [state, action]
//! (Janner et al. 2022, diffuser/models/temporal.py; reference.md C.1).

use burn::module::{Initializer, Param};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::softmax;

use crate::ModelConfig;
use crate::ops::reference::mish;
use crate::ops::{group_norm_mish, matmul, time_unfold};

fn kaiming<const D: usize>(shape: [usize; D], fan_in: usize, device: &Device) -> Param<Tensor<D>> {
    // PyTorch's default for convolutions and linear layers: U(±1/√fan_in).
    Initializer::KaimingUniform {
        gain: 1.0 / 3f64.sqrt(),
        fan_out_only: false,
    }
    .init_with(shape, Some(fan_in), None, device)
}

/// A 1-D convolution over the horizon on channels-last data (B, H, C), as one matrix product:
/// the K shifted copies of the padded input side by side (B·H', K·C) times a (K·C, O) weight.
/// This is the same operator as Conv1d (same padding, or stride 2 with padding 1), laid out so
/// that the whole U-Net needs no transposes and every FLOP lands in one large GEMM, several
/// times faster on flex than its direct convolution (forward and backward).
#[derive(Module, Debug)]
pub struct TemporalConv {
    weight: Param<Tensor<2>>,
    bias: Param<Tensor<1>>,
    kernel: usize,
    stride: usize,
}

impl TemporalConv {
    fn new(c_in: usize, c_out: usize, kernel: usize, stride: usize, device: &Device) -> Self {
        let fan_in = c_in * kernel;
        Self {
            weight: kaiming([kernel * c_in, c_out], fan_in, device),
            bias: kaiming([c_out], fan_in, device),
            kernel,
            stride,
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, h, c] = x.dims();
        let k = self.kernel;
        let (cols, h_out) = if k == 1 {
            (x, h)
        } else {
            let cols = time_unfold(x, k, self.stride);
            let h_out = cols.dims()[1];
            (cols, h_out)
        };
        let o = self.bias.dims()[0];
        let y = matmul(cols.reshape([b * h_out, k * c]), self.weight.val())
            + self.bias.val().unsqueeze_dim::<2>(0);
        y.reshape([b, h_out, o])
    }
}

/// ConvTranspose1d(kernel 4, stride 2, padding 1) on channels-last data, doubling H: even
/// outputs are x[j]·W₁ + x[j−1]·W₃, odd ones x[j+1]·W₀ + x[j]·W₂, each one matrix product.
#[derive(Module, Debug)]
pub struct Upsample {
    w_even: Param<Tensor<2>>,
    w_odd: Param<Tensor<2>>,
    bias: Param<Tensor<1>>,
}

impl Upsample {
    fn new(c: usize, device: &Device) -> Self {
        let fan_in = c * 4;
        Self {
            w_even: kaiming([2 * c, c], fan_in, device),
            w_odd: kaiming([2 * c, c], fan_in, device),
            bias: kaiming([c], fan_in, device),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, h, c] = x.dims();
        let xp = x.pad((0, 0, 1, 1), 0.0);
        let at = |j: usize| xp.clone().narrow(1, j, h);
        let mm = |parts: Vec<Tensor<3>>, w: &Param<Tensor<2>>| {
            matmul(Tensor::cat(parts, 2).reshape([b * h, 2 * c]), w.val()).reshape([b, h, 1, c])
        };
        let even = mm(vec![at(1), at(0)], &self.w_even);
        let odd = mm(vec![at(2), at(1)], &self.w_odd);
        Tensor::cat(vec![even, odd], 2).reshape([b, 2 * h, c]) + self.bias.val().reshape([1, 1, c])
    }
}

/// GroupNorm over channels-last data: statistics over the horizon and each group's channels.
#[derive(Module, Debug)]
pub struct GroupNormCl {
    gamma: Param<Tensor<1>>,
    beta: Param<Tensor<1>>,
    groups: usize,
}

impl GroupNormCl {
    fn new(groups: usize, c: usize, device: &Device) -> Self {
        Self {
            gamma: Initializer::Ones.init([c], device),
            beta: Initializer::Zeros.init([c], device),
            groups,
        }
    }
}

/// Conv (same padding) → GroupNorm → Mish.
#[derive(Module, Debug)]
pub struct Conv1dBlock {
    conv: TemporalConv,
    norm: GroupNormCl,
}

impl Conv1dBlock {
    fn new(c_in: usize, c_out: usize, kernel: usize, groups: usize, device: &Device) -> Self {
        Self {
            conv: TemporalConv::new(c_in, c_out, kernel, 1, device),
            norm: GroupNormCl::new(groups, c_out, device),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let norm = &self.norm;
        group_norm_mish(
            self.conv.forward(x),
            norm.gamma.val(),
            norm.beta.val(),
            norm.groups,
        )
    }
}

/// Two conv blocks with the step embedding added between them, plus a (1×1 conv) residual.
#[derive(Module, Debug)]
pub struct ResidualTemporalBlock {
    block1: Conv1dBlock,
    block2: Conv1dBlock,
    time: Linear,
    residual: Option<TemporalConv>,
}

impl ResidualTemporalBlock {
    fn new(c_in: usize, c_out: usize, cfg: &ModelConfig, device: &Device) -> Self {
        Self {
            block1: Conv1dBlock::new(c_in, c_out, cfg.kernel, cfg.groups, device),
            block2: Conv1dBlock::new(c_out, c_out, cfg.kernel, cfg.groups, device),
            time: LinearConfig::new(cfg.dim, c_out).init(device),
            residual: (c_in != c_out).then(|| TemporalConv::new(c_in, c_out, 1, 1, device)),
        }
    }

    /// x: (B, H, C), t: (B, dim).
    fn forward(&self, x: Tensor<3>, t: Tensor<2>) -> Tensor<3> {
        let h = self.block1.forward(x.clone()) + self.time.forward(mish(t)).unsqueeze_dim::<3>(1);
        let h = self.block2.forward(h);
        match &self.residual {
            Some(r) => h + r.forward(x),
            None => h + x,
        }
    }
}

/// Diffuser's `Residual(PreNorm(LinearAttention))` over the horizon (helpers.py): keys
/// softmaxed along time, queries scaled by dim_head^−½, linear in H.
#[derive(Module, Debug)]
pub struct LinearAttention {
    norm: LayerNorm,
    to_qkv: Param<Tensor<2>>,
    to_out: TemporalConv,
    heads: usize,
    dim_head: usize,
}

impl LinearAttention {
    fn new(dim: usize, device: &Device) -> Self {
        let (heads, dim_head) = (4, 32);
        let hidden = heads * dim_head;
        Self {
            norm: LayerNormConfig::new(dim).init(device),
            to_qkv: kaiming([dim, hidden * 3], dim, device),
            to_out: TemporalConv::new(hidden, dim, 1, 1, device),
            heads,
            dim_head,
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, h, c] = x.dims();
        let hidden = self.heads * self.dim_head;
        let qkv = self
            .norm
            .forward(x.clone())
            .reshape([b * h, c])
            .matmul(self.to_qkv.val());
        // (B·H, 3·hidden) → (B, heads, dim_head, H) for each of q, k, v.
        let split = |k: usize| {
            qkv.clone()
                .narrow(1, k * hidden, hidden)
                .reshape([b, h, self.heads, self.dim_head])
                .permute([0, 2, 3, 1])
        };
        let q = split(0) * (self.dim_head as f64).powf(-0.5);
        let k = softmax(split(1), 3);
        let v = split(2);
        // context[d, e] = Σ_t k[d, t] v[e, t]; out[e, t] = Σ_d context[d, e] q[d, t]
        let context = k.matmul(v.swap_dims(2, 3));
        let out = context
            .swap_dims(2, 3)
            .matmul(q)
            .permute([0, 3, 1, 2])
            .reshape([b, h, hidden]);
        self.to_out.forward(out) + x
    }
}

#[derive(Module, Debug)]
pub struct DownLevel {
    res1: ResidualTemporalBlock,
    res2: ResidualTemporalBlock,
    attn: Option<LinearAttention>,
    down: Option<TemporalConv>,
}

#[derive(Module, Debug)]
pub struct UpLevel {
    res1: ResidualTemporalBlock,
    res2: ResidualTemporalBlock,
    attn: Option<LinearAttention>,
    up: Upsample,
}

/// Codes as the (B, K) one-hot rows [`TemporalUnet::forward_coded`] takes (a code of K or
/// more is refused by the caller: see [`crate::DiffusionPolicy::sample_windows_coded`]).
pub fn one_hot(codes: &[usize], k: usize, device: &Device) -> Tensor<2> {
    let mut v = vec![0f32; codes.len() * k];
    for (row, &c) in codes.iter().enumerate() {
        v[row * k + c] = 1.0;
    }
    Tensor::from_data(TensorData::new(v, [codes.len(), k]), device)
}

/// The latent-conditioned extension (the paper's section 4, appendix F): an embedding of each
/// of K codes, added to the step embedding so that every residual block sees it, and the
/// variational posterior q_φ(z | τ⁰), an MLP from a flattened (normalised) window to K logits.
/// The posterior lives in the network's module so that policy files, checkpoints and published
/// snapshots carry it with the embedding (a BC start hands both to DPAIL); actors never call
/// it: they draw z from the uniform prior, once per episode.
#[derive(Module, Debug)]
pub struct LatentCodes {
    /// K × dim.
    embedding: Param<Tensor<2>>,
    posterior: Vec<Linear>,
    codes: usize,
}

impl LatentCodes {
    fn new(cfg: &ModelConfig, device: &Device) -> Self {
        let (k, hidden) = (cfg.latent_codes, cfg.latent_hidden);
        let input = cfg.horizon * cfg.transition_dim();
        Self {
            // On the scale of the step embedding's output (its Linear layers' U(±1/√fan_in)
            // weights give entries of about ±0.5), so a code moves the blocks from the start.
            embedding: Initializer::Normal {
                mean: 0.0,
                std: 0.5,
            }
            .init([k, cfg.dim], device),
            posterior: vec![
                LinearConfig::new(input, hidden).init(device),
                LinearConfig::new(hidden, hidden).init(device),
                LinearConfig::new(hidden, k).init(device),
            ],
            codes: k,
        }
    }

    /// Logits of q_φ(z | τ⁰) for windows (B, H, D): (B, K).
    fn logits(&self, windows: Tensor<3>) -> Tensor<2> {
        let [b, h, d] = windows.dims();
        let mut x = windows.reshape([b, h * d]);
        let last = self.posterior.len() - 1;
        for (i, layer) in self.posterior.iter().enumerate() {
            x = layer.forward(x);
            if i < last {
                x = mish(x);
            }
        }
        x
    }
}

#[derive(Module, Debug)]
pub struct TemporalUnet {
    time1: Linear,
    time2: Linear,
    downs: Vec<DownLevel>,
    mid1: ResidualTemporalBlock,
    mid_attn: Option<LinearAttention>,
    mid2: ResidualTemporalBlock,
    ups: Vec<UpLevel>,
    final_block: Conv1dBlock,
    final_conv: TemporalConv,
    latent: Option<LatentCodes>,
    dim: usize,
}

impl TemporalUnet {
    pub fn new(cfg: &ModelConfig, device: &Device) -> Self {
        let transition = cfg.transition_dim();
        let mut chans = vec![transition];
        chans.extend(cfg.dim_mults.iter().map(|m| cfg.dim * m));
        let pairs: Vec<(usize, usize)> = chans.windows(2).map(|w| (w[0], w[1])).collect();
        let n = pairs.len();
        let attn = |c: usize| cfg.attention.then(|| LinearAttention::new(c, device));
        let downs = pairs
            .iter()
            .enumerate()
            .map(|(i, &(ci, co))| DownLevel {
                res1: ResidualTemporalBlock::new(ci, co, cfg, device),
                res2: ResidualTemporalBlock::new(co, co, cfg, device),
                attn: attn(co),
                down: (i + 1 < n).then(|| TemporalConv::new(co, co, 3, 2, device)),
            })
            .collect();
        let mid = *chans.last().expect("at least one level");
        let ups = pairs[1..]
            .iter()
            .rev()
            .map(|&(ci, co)| UpLevel {
                res1: ResidualTemporalBlock::new(2 * co, ci, cfg, device),
                res2: ResidualTemporalBlock::new(ci, ci, cfg, device),
                attn: attn(ci),
                up: Upsample::new(ci, device),
            })
            .collect();
        Self {
            time1: LinearConfig::new(cfg.dim, cfg.dim * 4).init(device),
            time2: LinearConfig::new(cfg.dim * 4, cfg.dim).init(device),
            downs,
            mid1: ResidualTemporalBlock::new(mid, mid, cfg, device),
            mid_attn: attn(mid),
            mid2: ResidualTemporalBlock::new(mid, mid, cfg, device),
            ups,
            final_block: Conv1dBlock::new(cfg.dim, cfg.dim, cfg.kernel, cfg.groups, device),
            final_conv: TemporalConv::new(cfg.dim, transition, 1, 1, device),
            latent: (cfg.latent_codes > 0).then(|| LatentCodes::new(cfg, device)),
            dim: cfg.dim,
        }
    }

    /// Sinusoidal embedding of the diffusion step: [sin(t·f_k), cos(t·f_k)],
    /// f_k = exp(−k·ln(10⁴)/(half−1)).
    fn step_embedding(&self, t: Tensor<1>) -> Tensor<2> {
        let half = self.dim / 2;
        let device = t.device();
        let scale = (10000f64).ln() / (half as f64 - 1.0);
        let freqs: Vec<f32> = (0..half)
            .map(|k| (-(k as f64) * scale).exp() as f32)
            .collect();
        let freqs =
            Tensor::<1>::from_data(TensorData::new(freqs, [half]), &device).unsqueeze_dim::<2>(0);
        let arg = t.unsqueeze_dim::<2>(1) * freqs;
        Tensor::cat(vec![arg.clone().sin(), arg.cos()], 1)
    }

    /// x: (B, H, D) windows, t: (B,) diffusion steps as floats → predicted noise (B, H, D).
    /// A latent-conditioned net run without codes adds no code embedding.
    pub fn forward(&self, x: Tensor<3>, t: Tensor<1>) -> Tensor<3> {
        self.forward_coded(x, t, None)
    }

    /// The latent codes K (0: an unconditioned net).
    pub fn latent_codes(&self) -> usize {
        self.latent.as_ref().map_or(0, |l| l.codes)
    }

    /// The code embedding, K × dim (None for an unconditioned net): what a code adds to the
    /// step embedding.
    pub fn code_embedding(&self) -> Option<Tensor<2>> {
        self.latent.as_ref().map(|l| l.embedding.val())
    }

    /// The posterior's logits over the codes for windows (B, H, D), normalised: (B, K); None
    /// for an unconditioned net.
    pub fn posterior_logits(&self, windows: Tensor<3>) -> Option<Tensor<2>> {
        self.latent.as_ref().map(|l| l.logits(windows))
    }

    /// [`TemporalUnet::forward`] with each window's code given as a (B, K) row (one-hot, or
    /// any weights over the codes), whose embedding is added to the step embedding. Ignored
    /// by an unconditioned net.
    pub fn forward_coded(&self, x: Tensor<3>, t: Tensor<1>, codes: Option<Tensor<2>>) -> Tensor<3> {
        let mut temb = self
            .time2
            .forward(mish(self.time1.forward(self.step_embedding(t))));
        if let (Some(l), Some(c)) = (&self.latent, codes) {
            temb = temb + c.matmul(l.embedding.val());
        }
        // Channels-last throughout: (B, H, D) is already (batch, time, channels).
        let mut x = x;
        let mut skips = Vec::with_capacity(self.downs.len());
        for level in &self.downs {
            x = level
                .res2
                .forward(level.res1.forward(x, temb.clone()), temb.clone());
            if let Some(a) = &level.attn {
                x = a.forward(x);
            }
            skips.push(x.clone());
            if let Some(d) = &level.down {
                x = d.forward(x);
            }
        }
        x = self.mid1.forward(x, temb.clone());
        if let Some(a) = &self.mid_attn {
            x = a.forward(x);
        }
        x = self.mid2.forward(x, temb.clone());
        for level in &self.ups {
            let skip = skips.pop().expect("one skip per level");
            x = Tensor::cat(vec![x, skip], 2);
            x = level
                .res2
                .forward(level.res1.forward(x, temb.clone()), temb.clone());
            if let Some(a) = &level.attn {
                x = a.forward(x);
            }
            x = level.up.forward(x);
        }
        self.final_conv.forward(self.final_block.forward(x))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::reference::group_norm;
    use burn::nn::conv::{Conv1dConfig, ConvTranspose1dConfig};
    use burn::nn::{GroupNormConfig, PaddingConfig1d};

    fn close(a: Tensor<3>, b: Tensor<3>, what: &str) {
        assert_eq!(a.dims(), b.dims(), "{what}: shapes");
        let a: Vec<f32> = a.into_data().try_to_vec().unwrap();
        let b: Vec<f32> = b.into_data().try_to_vec().unwrap();
        let worst = crate::max_abs_diff(&a, &b);
        assert!(
            worst < 1e-4,
            "{what}: differs from burn's module by {worst}"
        );
    }

    fn input(b: usize, c: usize, h: usize, device: &Device) -> Tensor<3> {
        let v: Vec<f32> = (0..b * c * h)
            .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
            .collect();
        Tensor::from_data(TensorData::new(v, [b, c, h]), device)
    }

    /// Our channels-last layers against burn's Conv1d, ConvTranspose1d and GroupNorm (which
    /// take (B, C, H)) with the same weights rearranged.
    #[test]
    fn channels_last_layers_equal_burns_modules() {
        let d = Device::flex();
        let (b, c, o, h) = (3, 8, 16, 8);
        let x = input(b, c, h, &d); // (B, C, H)
        let xl = x.clone().swap_dims(1, 2);
        for (k, stride) in [(5, 1), (3, 2), (1, 1)] {
            let reference = Conv1dConfig::new(c, o, k)
                .with_stride(stride)
                .with_padding(PaddingConfig1d::Explicit(k / 2, k / 2))
                .init(&d);
            // burn: weight [O, C, K]; ours: row j·C + c of a (K·C, O) matrix.
            let w = reference
                .weight
                .val()
                .permute([2, 1, 0])
                .reshape([k * c, o]);
            let ours = TemporalConv {
                weight: Param::from_tensor(w),
                bias: Param::from_tensor(reference.bias.as_ref().unwrap().val()),
                kernel: k,
                stride,
            };
            close(
                ours.forward(xl.clone()),
                reference.forward(x.clone()).swap_dims(1, 2),
                &format!("conv k{k} s{stride}"),
            );
        }
        let reference = ConvTranspose1dConfig::new([c, c], 4)
            .with_stride(2)
            .with_padding(1)
            .init(&d);
        // burn: weight [C_in, C_out, K].
        let wt = reference.weight.val();
        let tap = |k: usize| wt.clone().narrow(2, k, 1).reshape([c, c]);
        let up = Upsample {
            w_even: Param::from_tensor(Tensor::cat(vec![tap(1), tap(3)], 0)),
            w_odd: Param::from_tensor(Tensor::cat(vec![tap(0), tap(2)], 0)),
            bias: Param::from_tensor(reference.bias.as_ref().unwrap().val()),
        };
        close(
            up.forward(xl.clone()),
            reference.forward(x.clone()).swap_dims(1, 2),
            "upsample",
        );
        let gn = GroupNormConfig::new(4, c).init(&d);
        let ours = GroupNormCl::new(4, c, &d);
        close(
            group_norm(xl, ours.gamma.val(), ours.beta.val(), ours.groups),
            gn.forward(x).swap_dims(1, 2),
            "group norm",
        );
    }

    #[test]
    fn closed_form_mish_equals_burns() {
        let device = Device::flex();
        let xs: Vec<f32> = (-600..=600).map(|i| i as f32 * 0.05).collect();
        let x = Tensor::<1>::from_data(TensorData::new(xs.clone(), [xs.len()]), &device);
        let ours: Vec<f32> = mish(x.clone()).into_data().try_to_vec().unwrap();
        let burns: Vec<f32> = burn::tensor::activation::mish(x)
            .into_data()
            .try_to_vec()
            .unwrap();
        for ((a, b), x) in ours.iter().zip(&burns).zip(&xs) {
            assert!(
                (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                "mish({x}): {a} vs {b}"
            );
        }
    }
}
