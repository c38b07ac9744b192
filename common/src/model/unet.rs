//! Diffuser's temporal U-Net ε_θ(τ^i, i) over a window of H transitions [state, action]
//! (Janner et al. 2022, diffuser/models/temporal.py; reference.md C.1).

use burn::nn::conv::{Conv1d, Conv1dConfig, ConvTranspose1d, ConvTranspose1dConfig};
use burn::nn::{
    GroupNorm, GroupNormConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig1d,
};
use burn::prelude::*;
use burn::tensor::activation::{mish, softmax};

use super::ModelConfig;

/// Conv1d (same padding) → GroupNorm → Mish.
#[derive(Module, Debug)]
pub struct Conv1dBlock {
    conv: Conv1d,
    norm: GroupNorm,
}

impl Conv1dBlock {
    fn new(c_in: usize, c_out: usize, kernel: usize, groups: usize, device: &Device) -> Self {
        Self {
            conv: Conv1dConfig::new(c_in, c_out, kernel)
                .with_padding(PaddingConfig1d::Explicit(kernel / 2, kernel / 2))
                .init(device),
            norm: GroupNormConfig::new(groups, c_out).init(device),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        mish(self.norm.forward(self.conv.forward(x)))
    }
}

/// Two conv blocks with the step embedding added between them, plus a (1×1 conv) residual.
#[derive(Module, Debug)]
pub struct ResidualTemporalBlock {
    block1: Conv1dBlock,
    block2: Conv1dBlock,
    time: Linear,
    residual: Option<Conv1d>,
}

impl ResidualTemporalBlock {
    fn new(c_in: usize, c_out: usize, cfg: &ModelConfig, device: &Device) -> Self {
        Self {
            block1: Conv1dBlock::new(c_in, c_out, cfg.kernel, cfg.groups, device),
            block2: Conv1dBlock::new(c_out, c_out, cfg.kernel, cfg.groups, device),
            time: LinearConfig::new(cfg.dim, c_out).init(device),
            residual: (c_in != c_out).then(|| Conv1dConfig::new(c_in, c_out, 1).init(device)),
        }
    }

    fn forward(&self, x: Tensor<3>, t: Tensor<2>) -> Tensor<3> {
        let h = self.block1.forward(x.clone()) + self.time.forward(mish(t)).unsqueeze_dim::<3>(2);
        let h = self.block2.forward(h);
        match &self.residual {
            Some(r) => h + r.forward(x),
            None => h + x,
        }
    }
}

/// Diffuser's `Residual(PreNorm(LinearAttention))` over the horizon: softmax over keys along
/// time, softmax over the head dimension for queries, linear in H.
#[derive(Module, Debug)]
pub struct LinearAttention {
    norm: LayerNorm,
    to_qkv: Conv1d,
    to_out: Conv1d,
    heads: usize,
    dim_head: usize,
}

impl LinearAttention {
    fn new(dim: usize, device: &Device) -> Self {
        let (heads, dim_head) = (4, 32);
        let hidden = heads * dim_head;
        Self {
            norm: LayerNormConfig::new(dim).init(device),
            to_qkv: Conv1dConfig::new(dim, hidden * 3, 1)
                .with_bias(false)
                .init(device),
            to_out: Conv1dConfig::new(hidden, dim, 1).init(device),
            heads,
            dim_head,
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, c, h] = x.dims();
        // LayerNorm over channels: move channels last and back.
        let xn = self.norm.forward(x.clone().swap_dims(1, 2)).swap_dims(1, 2);
        let qkv = self.to_qkv.forward(xn);
        let hidden = self.heads * self.dim_head;
        let split = |k: usize| {
            qkv.clone()
                .narrow(1, k * hidden, hidden)
                .reshape([b, self.heads, self.dim_head, h])
        };
        let q = softmax(split(0), 2) * (self.dim_head as f64).powf(-0.5);
        let k = softmax(split(1), 3);
        let v = split(2);
        // context[d, e] = Σ_t k[d, t] v[e, t]; out[e, t] = Σ_d context[d, e] q[d, t]
        let context = k.matmul(v.swap_dims(2, 3));
        let out = context.swap_dims(2, 3).matmul(q).reshape([b, hidden, h]);
        let _ = c;
        self.to_out.forward(out) + x
    }
}

#[derive(Module, Debug)]
pub struct DownLevel {
    res1: ResidualTemporalBlock,
    res2: ResidualTemporalBlock,
    attn: Option<LinearAttention>,
    down: Option<Conv1d>,
}

#[derive(Module, Debug)]
pub struct UpLevel {
    res1: ResidualTemporalBlock,
    res2: ResidualTemporalBlock,
    attn: Option<LinearAttention>,
    up: ConvTranspose1d,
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
    final_conv: Conv1d,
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
                down: (i + 1 < n).then(|| {
                    Conv1dConfig::new(co, co, 3)
                        .with_stride(2)
                        .with_padding(PaddingConfig1d::Explicit(1, 1))
                        .init(device)
                }),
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
                up: ConvTranspose1dConfig::new([ci, ci], 4)
                    .with_stride(2)
                    .with_padding(1)
                    .init(device),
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
            final_conv: Conv1dConfig::new(cfg.dim, transition, 1).init(device),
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
    pub fn forward(&self, x: Tensor<3>, t: Tensor<1>) -> Tensor<3> {
        let temb = self
            .time2
            .forward(mish(self.time1.forward(self.step_embedding(t))));
        let mut x = x.swap_dims(1, 2);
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
            x = Tensor::cat(vec![x, skip], 1);
            x = level
                .res2
                .forward(level.res1.forward(x, temb.clone()), temb.clone());
            if let Some(a) = &level.attn {
                x = a.forward(x);
            }
            x = level.up.forward(x);
        }
        self.final_conv
            .forward(self.final_block.forward(x))
            .swap_dims(1, 2)
    }
}
