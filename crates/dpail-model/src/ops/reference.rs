//! The composed forms of the U-Net's custom operations, from burn's primitives only: what
//! backends without the custom kernels (wgpu) run, and what the kernels are tested against.

use burn::prelude::*;

use super::fused::unfolded_len;

/// Mish, x·tanh(softplus(x)), in the closed form x·n/(n+2) with n = eˣ(eˣ+2): exact, and
/// 10× faster on flex than burn's tanh-of-softplus (whose tanh is scalar there). Inputs above
/// 20 give n/(n+2) = 1 in f32, so clamping there only avoids eˣ overflowing.
pub fn mish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let e = x.clone().clamp_max(20.0).exp();
    let n = e.clone() * (e + 2.0);
    x * n.clone() / (n + 2.0)
}

/// GroupNorm(x)·γ + β over channels-last (B, H, C), composed from burn's ops (eps 1e-5).
pub fn group_norm(x: Tensor<3>, gamma: Tensor<1>, beta: Tensor<1>, g: usize) -> Tensor<3> {
    let [b, h, c] = x.dims();
    let xg = x.reshape([b, h, g, c / g]);
    let mean = xg.clone().mean_dim(3).mean_dim(1);
    let centred = xg - mean;
    let var = centred.clone().square().mean_dim(3).mean_dim(1);
    let xn = (centred / (var + 1e-5).sqrt()).reshape([b, h, c]);
    xn * gamma.reshape([1, 1, c]) + beta.reshape([1, 1, c])
}

/// The composed form: what other backends run, and what the custom op is tested against.
pub fn time_unfold_composed(x: Tensor<3>, kernel: usize, stride: usize) -> Tensor<3> {
    let [b, h, c] = x.dims();
    let pad = kernel / 2;
    let ho = unfolded_len(h, kernel, stride);
    let xp = x.pad((0, 0, pad, pad), 0.0);
    let shifted = (0..kernel)
        .map(|j| {
            let s = xp.clone().narrow(1, j, (ho - 1) * stride + 1);
            if stride == 1 {
                s
            } else {
                // Every stride-th step: pad to a multiple of the stride, then take phase 0.
                let len = ho * stride;
                let s = s.pad((0, 0, 0, len - ((ho - 1) * stride + 1)), 0.0);
                s.reshape([b, ho, stride, c])
                    .narrow(2, 0, 1)
                    .reshape([b, ho, c])
            }
        })
        .collect();
    Tensor::cat(shifted, 2)
}

/// The composed form of [`group_norm_mish`]: burn's ops (the U-Net's GroupNorm, then Mish).
pub fn group_norm_mish_composed(
    x: Tensor<3>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    groups: usize,
) -> Tensor<3> {
    mish(group_norm(x, gamma, beta, groups))
}
