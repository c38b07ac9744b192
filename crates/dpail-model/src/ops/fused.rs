//! Two of the U-Net's layers as custom operations with hand-written backward passes on
//! burn-flex (and under its autodiff): the im2col of the temporal convolutions, and GroupNorm
//! followed by Mish.
//!
//! Composed from burn's primitives, the K shifted copies of a padded (B, H, C) input cost a pad,
//! K strided narrows and a concatenation forward, and backward a zero-filled, padded-size
//! gradient per tap plus K−1 additions: burn-flex's strided copies, memmove and memset were a
//! fifth of a DPAIL update in perf (docs/results.md). GroupNorm + Mish composed is about twenty
//! element-wise passes forward and backward, each allocating its output. Here the im2col is one
//! pass each way, and GroupNorm + Mish one pass over each batch element's (H, C) block forward
//! (statistics, normalisation, affine and Mish while it is in cache) and two backward. Other
//! backends (wgpu) keep the composed forms, which compute the same values (tests below).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind, unary};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, AutodiffBackend, Backend, Flex, TensorMetadata, backend_extension};
use burn::prelude::*;

use super::reference::{group_norm_mish_composed, time_unfold_composed};
use super::{f32_slice, on_flex};

/// Output length of a window of `kernel` taps with zero padding `kernel / 2` and `stride`
/// (1 or 2) over `h` steps: Conv1d's `(h + 2·pad − kernel) / stride + 1`.
pub fn unfolded_len(h: usize, kernel: usize, stride: usize) -> usize {
    (h + 2 * (kernel / 2) - kernel) / stride + 1
}

#[backend_extension(Flex, Autodiff)]
pub trait FusedOps: Backend {
    /// (B, H, C) → (B, H_out, K·C): row o holds x[o·stride + j − K/2] for taps j = 0..K side by
    /// side (zeros outside 0..H).
    fn time_unfold(x: FloatTensor<Self>, kernel: usize, stride: usize) -> FloatTensor<Self>;
    /// The adjoint of [`time_unfold`](FusedOps::time_unfold) for an input of `h` steps:
    /// each tap's block summed back onto the step it was copied from.
    fn time_fold(
        cols: FloatTensor<Self>,
        h: usize,
        kernel: usize,
        stride: usize,
    ) -> FloatTensor<Self>;
    /// mish(GroupNorm(x)·γ + β) over channels-last (B, H, C): statistics over the horizon and
    /// each of `groups` contiguous channel groups, eps 1e-5.
    fn group_norm_mish(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        groups: usize,
    ) -> FloatTensor<Self>;
    /// Gradients of [`group_norm_mish`](FusedOps::group_norm_mish) with respect to x, γ
    /// and β, given the output's gradient.
    fn group_norm_mish_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        groups: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

fn dims3(shape: &[usize], what: &str) -> [usize; 3] {
    match shape {
        &[a, b, c] => [a, b, c],
        other => panic!("{what}: expected a rank-3 tensor, got shape {other:?}"),
    }
}

fn flex_tensor(values: Vec<f32>, shape: [usize; 3]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

impl FusedOps for Flex {
    fn time_unfold(x: FlexTensor, kernel: usize, stride: usize) -> FlexTensor {
        let x = x.to_contiguous();
        let [b, h, c] = dims3(x.layout().shape(), "time_unfold");
        let src = f32_slice(&x);
        let ho = unfolded_len(h, kernel, stride);
        let pad = kernel / 2;
        let row = kernel * c;
        // Every element written once: copied rows, zeros only where a tap falls in the padding.
        let mut out = Vec::with_capacity(b * ho * row);
        for xs in src.chunks_exact(h * c) {
            for o in 0..ho {
                for j in 0..kernel {
                    let t = (o * stride + j) as isize - pad as isize;
                    if (0..h as isize).contains(&t) {
                        let t = t as usize;
                        out.extend_from_slice(&xs[t * c..(t + 1) * c]);
                    } else {
                        out.resize(out.len() + c, 0.0);
                    }
                }
            }
        }
        flex_tensor(out, [b, ho, row])
    }

    fn time_fold(cols: FlexTensor, h: usize, kernel: usize, stride: usize) -> FlexTensor {
        let cols = cols.to_contiguous();
        let [b, ho, row] = dims3(cols.layout().shape(), "time_fold");
        assert!(
            row.is_multiple_of(kernel),
            "time_fold: {row} columns for {kernel} taps"
        );
        assert_eq!(
            ho,
            unfolded_len(h, kernel, stride),
            "time_fold: output length"
        );
        let c = row / kernel;
        let src = f32_slice(&cols);
        let pad = kernel / 2;
        let mut out = vec![0f32; b * h * c];
        for (dx, g) in out.chunks_exact_mut(h * c).zip(src.chunks_exact(ho * row)) {
            for (o, g_row) in g.chunks_exact(row).enumerate() {
                for j in 0..kernel {
                    let t = (o * stride + j) as isize - pad as isize;
                    if (0..h as isize).contains(&t) {
                        let t = t as usize;
                        let to = &mut dx[t * c..(t + 1) * c];
                        for (d, s) in to.iter_mut().zip(&g_row[j * c..(j + 1) * c]) {
                            *d += s;
                        }
                    }
                }
            }
        }
        flex_tensor(out, [b, h, c])
    }

    fn group_norm_mish(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        groups: usize,
    ) -> FlexTensor {
        let inputs = GnInputs::new(x, gamma, beta);
        let args = inputs.args(groups);
        let [b, h, c] = inputs.dims;
        let mut out = vec![0f32; b * h * c];
        with_simd!(gn_mish_forward(&args, &mut out));
        flex_tensor(out, [b, h, c])
    }

    fn group_norm_mish_backward(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        grad: FlexTensor,
        groups: usize,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let inputs = GnInputs::new(x, gamma, beta);
        let args = inputs.args(groups);
        let [b, h, c] = inputs.dims;
        let grad = grad.to_contiguous();
        assert_eq!(
            grad.layout().shape(),
            inputs.x.layout().shape(),
            "gradient shape"
        );
        let mut dx = vec![0f32; b * h * c];
        let (mut dgamma, mut dbeta) = (vec![0f32; c], vec![0f32; c]);
        with_simd!(gn_mish_backward(
            &args,
            f32_slice(&grad),
            &mut dx,
            &mut dgamma,
            &mut dbeta
        ));
        (
            flex_tensor(dx, [b, h, c]),
            FlexTensor::from_data(TensorData::new(dgamma, [c])),
            FlexTensor::from_data(TensorData::new(dbeta, [c])),
        )
    }
}

/// The fused loops are plain Rust that LLVM vectorises for the target features of the function
/// they are inlined into: each has a baseline (SSE2) and an AVX-512 / AVX2+FMA copy, picked at
/// run time (std caches the CPU check).
macro_rules! with_simd {
    ($f:ident($($arg:expr),* $(,)?)) => {{
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F, which is all the copy was compiled for.
                unsafe { simd::$f::avx512($($arg),*) }
            } else if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the CPU has AVX2 and FMA, which is all the copy was compiled for.
                unsafe { simd::$f::avx2($($arg),*) }
            } else {
                $f($($arg),*)
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $f($($arg),*)
        }
    }};
}
use with_simd;

/// Wider-instruction copies of the fused loops (see [`with_simd`]): for each loop `f`, a
/// module `f` with `avx512` and `avx2` functions that inline it under those target features.
#[cfg(target_arch = "x86_64")]
mod simd {
    use super::GnArgs;

    macro_rules! copies {
        ($f:ident($($arg:ident: $ty:ty),*)) => {
            pub mod $f {
                use super::GnArgs;

                #[target_feature(enable = "avx512f")]
                pub fn avx512($($arg: $ty),*) {
                    super::super::$f($($arg),*)
                }

                #[target_feature(enable = "avx2,fma")]
                pub fn avx2($($arg: $ty),*) {
                    super::super::$f($($arg),*)
                }
            }
        };
    }

    copies!(gn_mish_forward(args: &GnArgs<'_>, out: &mut [f32]));
    copies!(gn_mish_backward(
        args: &GnArgs<'_>,
        dy: &[f32],
        dx: &mut [f32],
        dgamma: &mut [f32],
        dbeta: &mut [f32]
    ));
}

/// The fused GroupNorm + Mish's tensors, made contiguous.
struct GnInputs {
    x: FlexTensor,
    gamma: FlexTensor,
    beta: FlexTensor,
    dims: [usize; 3],
}

impl GnInputs {
    fn new(x: FlexTensor, gamma: FlexTensor, beta: FlexTensor) -> Self {
        let x = x.to_contiguous();
        let dims = dims3(x.layout().shape(), "group_norm_mish");
        let (gamma, beta) = (gamma.to_contiguous(), beta.to_contiguous());
        for (name, t) in [("gamma", &gamma), ("beta", &beta)] {
            assert_eq!(
                &t.layout().shape()[..],
                &[dims[2]],
                "group_norm_mish: {name} per channel"
            );
        }
        Self {
            x,
            gamma,
            beta,
            dims,
        }
    }

    fn args(&self, groups: usize) -> GnArgs<'_> {
        GnArgs {
            x: f32_slice(&self.x),
            gamma: f32_slice(&self.gamma),
            beta: f32_slice(&self.beta),
            groups,
            h: self.dims[1],
            c: self.dims[2],
        }
    }
}

/// The inputs of the fused GroupNorm + Mish: x as (B, H, C) rows, γ and β per channel.
struct GnArgs<'a> {
    x: &'a [f32],
    gamma: &'a [f32],
    beta: &'a [f32],
    groups: usize,
    h: usize,
    c: usize,
}

#[inline(always)]
fn gn_mish_forward(a: &GnArgs<'_>, out: &mut [f32]) {
    let (h, c) = (a.h, a.c);
    let mut stats = GroupStats::new(a.groups, c);
    for (y, xb) in out.chunks_exact_mut(h * c).zip(a.x.chunks_exact(h * c)) {
        stats.fit(xb, a.gamma, a.beta);
        for (yr, xr) in y.chunks_exact_mut(c).zip(xb.chunks_exact(c)) {
            for (((y, x), s), t) in yr.iter_mut().zip(xr).zip(&stats.scale).zip(&stats.shift) {
                *y = mish_scalar(x * s + t).0;
            }
        }
    }
}

/// Gradients of mish(xn·γ + β): dz = dy·mish'(z); dβ = Σ dz, dγ = Σ dz·xn; with d = dz·γ,
/// dx = (d − mean_g(d) − xn·mean_g(d·xn)) / σ_g, means over each group's H·C/G elements.
#[inline(always)]
fn gn_mish_backward(
    a: &GnArgs<'_>,
    dy: &[f32],
    dx: &mut [f32],
    dgamma: &mut [f32],
    dbeta: &mut [f32],
) {
    let (h, c, groups) = (a.h, a.c, a.groups);
    let cg = c / groups;
    let n = (h * cg) as f32;
    let mut stats = GroupStats::new(groups, c);
    // Per batch element: d (kept so the second pass needs no exp) and per-channel sums of dz,
    // dz·xn, d and d·xn, folded into groups after the pass.
    let mut d = vec![0f32; h * c];
    let (mut s_dz, mut s_dzx, mut s_d, mut s_dx) =
        (vec![0f32; c], vec![0f32; c], vec![0f32; c], vec![0f32; c]);
    let (mut mean_d, mut mean_dxn) = (vec![0f32; c], vec![0f32; c]);
    let (gamma, beta) = (&a.gamma[..c], &a.beta[..c]);
    for ((dxb, xb), dyb) in dx
        .chunks_exact_mut(h * c)
        .zip(a.x.chunks_exact(h * c))
        .zip(dy.chunks_exact(h * c))
    {
        stats.fit(xb, gamma, beta);
        for v in [&mut s_dz, &mut s_dzx, &mut s_d, &mut s_dx] {
            v.fill(0.0);
        }
        let (mean_c, rstd_c) = (&stats.mean_c[..c], &stats.rstd_c[..c]);
        let (scale, shift) = (&stats.scale[..c], &stats.shift[..c]);
        for ((xr, dyr), dr) in xb
            .chunks_exact(c)
            .zip(dyb.chunks_exact(c))
            .zip(d.chunks_exact_mut(c))
        {
            for ch in 0..c {
                let x = xr[ch];
                let xn = (x - mean_c[ch]) * rstd_c[ch];
                let dz = dyr[ch] * mish_scalar(x * scale[ch] + shift[ch]).1;
                let dd = dz * gamma[ch];
                dr[ch] = dd;
                s_dz[ch] += dz;
                s_dzx[ch] += dz * xn;
                s_d[ch] += dd;
                s_dx[ch] += dd * xn;
            }
        }
        for g in 0..groups {
            let chans = g * cg..(g + 1) * cg;
            let sd: f32 = s_d[chans.clone()].iter().sum();
            let sdx: f32 = s_dx[chans.clone()].iter().sum();
            mean_d[chans.clone()].fill(sd / n);
            mean_dxn[chans].fill(sdx / n);
        }
        for ch in 0..c {
            dbeta[ch] += s_dz[ch];
            dgamma[ch] += s_dzx[ch];
        }
        for ((xr, dr), out) in xb
            .chunks_exact(c)
            .zip(d.chunks_exact(c))
            .zip(dxb.chunks_exact_mut(c))
        {
            for ch in 0..c {
                let r = rstd_c[ch];
                let xn = (xr[ch] - mean_c[ch]) * r;
                out[ch] = r * (dr[ch] - mean_d[ch] - xn * mean_dxn[ch]);
            }
        }
    }
}

/// Per channel of one (H, C) batch element: its group's mean and 1/σ, and the affine map
/// x ↦ x·scale + shift that normalises and applies γ, β in one multiply-add.
struct GroupStats {
    groups: usize,
    mean_c: Vec<f32>,
    rstd_c: Vec<f32>,
    scale: Vec<f32>,
    shift: Vec<f32>,
    acc: Vec<f32>,
}

impl GroupStats {
    fn new(groups: usize, c: usize) -> Self {
        assert!(
            groups > 0 && c.is_multiple_of(groups),
            "{c} channels in {groups} groups"
        );
        Self {
            groups,
            mean_c: vec![0.0; c],
            rstd_c: vec![0.0; c],
            scale: vec![0.0; c],
            shift: vec![0.0; c],
            acc: vec![0.0; c],
        }
    }

    /// Two passes (mean, then the centred variance), as the composed GroupNorm; sums run per
    /// channel over the horizon (vectorised across channels), then per group.
    #[inline(always)]
    fn fit(&mut self, xb: &[f32], gamma: &[f32], beta: &[f32]) {
        let c = self.mean_c.len();
        let cg = c / self.groups;
        let n = (xb.len() / c * cg) as f32;
        self.acc.fill(0.0);
        for row in xb.chunks_exact(c) {
            for (a, x) in self.acc.iter_mut().zip(row) {
                *a += x;
            }
        }
        for g in 0..self.groups {
            let chans = g * cg..(g + 1) * cg;
            let mean = self.acc[chans.clone()].iter().sum::<f32>() / n;
            self.mean_c[chans].fill(mean);
        }
        self.acc.fill(0.0);
        for row in xb.chunks_exact(c) {
            for ((a, x), m) in self.acc.iter_mut().zip(row).zip(&self.mean_c) {
                *a += (x - m) * (x - m);
            }
        }
        for g in 0..self.groups {
            let chans = g * cg..(g + 1) * cg;
            let var = self.acc[chans.clone()].iter().sum::<f32>() / n;
            self.rstd_c[chans].fill(1.0 / (var + 1e-5).sqrt());
        }
        for ch in 0..c {
            self.scale[ch] = self.rstd_c[ch] * gamma[ch];
            self.shift[ch] = beta[ch] - self.mean_c[ch] * self.scale[ch];
        }
    }
}

/// e^x for x ≤ 20 without a libm call, so that the loops around it vectorise: 2^k·p(r) with
/// k = round(x/ln 2), r = x − k·ln 2 (two-part ln 2) and p the degree-6 Taylor polynomial
/// (relative error below 3e-7 on |r| ≤ ln 2 / 2); inputs are clamped to [−87, 20].
#[inline(always)]
fn exp_approx(x: f32) -> f32 {
    let x = x.clamp(-87.0, 20.0);
    // Round to nearest by adding and removing 1.5·2²³ (no libm call: SSE2 has no round).
    const SHIFTER: f32 = 12_582_912.0;
    let k = (x * std::f32::consts::LOG2_E + SHIFTER) - SHIFTER;
    let r = x - k * 0.693_145_75 - k * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    p * f32::from_bits(((k as i32 + 127) as u32) << 23)
}

/// Mish and its derivative at z, in the closed form of [`super::reference::mish`]: with e = e^z and
/// n = e(e+2), mish = z·n/(n+2) and mish' = n/(n+2) + z·4e(e+1)/(n+2)².
#[inline(always)]
fn mish_scalar(z: f32) -> (f32, f32) {
    let e = exp_approx(z);
    let n = e * (e + 2.0);
    let d = n + 2.0;
    let t = n / d;
    (z * t, t + z * 4.0 * e * (e + 1.0) / (d * d))
}

#[derive(Debug)]
struct Unfold;

impl<B: Backend + FusedOps> Backward<B, 1> for Unfold {
    /// (input steps, kernel, stride)
    type State = (usize, usize, usize);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (h, kernel, stride) = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |g| {
            B::time_fold(g, h, kernel, stride)
        });
    }
}

#[derive(Debug)]
struct Fold;

impl<B: Backend + FusedOps> Backward<B, 1> for Fold {
    /// (kernel, stride)
    type State = (usize, usize);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
        let (kernel, stride) = ops.state;
        unary::<B, _>(ops.parents, ops.node, grads, |g| {
            B::time_unfold(g, kernel, stride)
        });
    }
}

impl<B: Backend + FusedOps, C: CheckpointStrategy> FusedOps for Autodiff<B, C> {
    fn time_unfold(x: FloatTensor<Self>, kernel: usize, stride: usize) -> FloatTensor<Self> {
        let h = x.shape()[1];
        match Unfold.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(
                (h, kernel, stride),
                B::time_unfold(x.into_primitive(), kernel, stride),
            ),
            OpsKind::UnTracked(prep) => {
                prep.finish(B::time_unfold(x.into_primitive(), kernel, stride))
            }
        }
    }

    fn time_fold(
        cols: FloatTensor<Self>,
        h: usize,
        kernel: usize,
        stride: usize,
    ) -> FloatTensor<Self> {
        match Fold.prepare::<C>([cols.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(
                (kernel, stride),
                B::time_fold(cols.into_primitive(), h, kernel, stride),
            ),
            OpsKind::UnTracked(prep) => {
                prep.finish(B::time_fold(cols.into_primitive(), h, kernel, stride))
            }
        }
    }

    fn group_norm_mish(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        groups: usize,
    ) -> FloatTensor<Self> {
        let prep = GroupNormMish
            .prepare::<C>([x.node(), gamma.node(), beta.node()])
            .compute_bound()
            .stateful();
        let (x, gamma, beta) = (
            x.into_primitive(),
            gamma.into_primitive(),
            beta.into_primitive(),
        );
        match prep {
            OpsKind::Tracked(prep) => prep.finish(
                (x.clone(), gamma.clone(), beta.clone(), groups),
                B::group_norm_mish(x, gamma, beta, groups),
            ),
            OpsKind::UnTracked(prep) => prep.finish(B::group_norm_mish(x, gamma, beta, groups)),
        }
    }

    /// Runs the inner backend's backward; its results are not tracked (DPAIL needs no
    /// second-order gradients).
    fn group_norm_mish_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        groups: usize,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (dx, dgamma, dbeta) = B::group_norm_mish_backward(
            x.into_primitive(),
            gamma.into_primitive(),
            beta.into_primitive(),
            grad.into_primitive(),
            groups,
        );
        (
            Self::from_inner(dx),
            Self::from_inner(dgamma),
            Self::from_inner(dbeta),
        )
    }
}

#[derive(Debug)]
struct GroupNormMish;

impl<B: Backend + FusedOps> Backward<B, 3> for GroupNormMish {
    /// (x, γ, β, groups)
    type State = (
        B::FloatTensorPrimitive,
        B::FloatTensorPrimitive,
        B::FloatTensorPrimitive,
        usize,
    );

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x, gamma, beta, groups) = ops.state;
        let (dx, dgamma, dbeta) = B::group_norm_mish_backward(x, gamma, beta, grad, groups);
        for (node, g) in [(node_x, dx), (node_gamma, dgamma), (node_beta, dbeta)] {
            if let Some(node) = node {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

/// (B, H, C) → (B, H_out, K·C), see [`FusedOps::time_unfold`]; the custom op on flex.
pub fn time_unfold(x: Tensor<3>, kernel: usize, stride: usize) -> Tensor<3> {
    if on_flex(&x) {
        Tensor::from_dispatch(<burn::backend::Dispatch as FusedOps>::time_unfold(
            x.into_dispatch(),
            kernel,
            stride,
        ))
    } else {
        time_unfold_composed(x, kernel, stride)
    }
}

/// mish(GroupNorm(x)·γ + β) on channels-last (B, H, C), see
/// [`FusedOps::group_norm_mish`]; the custom op on flex.
pub fn group_norm_mish(
    x: Tensor<3>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    groups: usize,
) -> Tensor<3> {
    if on_flex(&x) {
        Tensor::from_dispatch(<burn::backend::Dispatch as FusedOps>::group_norm_mish(
            x.into_dispatch(),
            gamma.into_dispatch(),
            beta.into_dispatch(),
            groups,
        ))
    } else {
        group_norm_mish_composed(x, gamma, beta, groups)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::max_abs_diff;

    fn ramp(shape: [usize; 3], device: &Device) -> Tensor<3> {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
            .collect();
        Tensor::from_data(TensorData::new(v, shape), device)
    }

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec().unwrap()
    }

    /// Forward values and the gradient of a weighted sum (so every column gets its own
    /// coefficient) against the composed form under autodiff, for each kernel and stride the
    /// U-Net uses and odd lengths.
    #[test]
    fn custom_unfold_equals_composed_forward_and_backward() {
        let device = Device::flex();
        for (h, kernel, stride) in [(16, 5, 1), (8, 3, 2), (4, 5, 1), (7, 5, 1), (1, 5, 1)] {
            let (b, c) = (3, 6);
            let x = ramp([b, h, c], &device);
            let ours = time_unfold(x.clone(), kernel, stride);
            let composed = time_unfold_composed(x.clone(), kernel, stride);
            assert_eq!(ours.dims(), composed.dims(), "h{h} k{kernel} s{stride}");
            assert_eq!(values(ours.clone()), values(composed.clone()));

            let weights = ramp(ours.dims(), &device);
            let grad = |f: fn(Tensor<3>, usize, usize) -> Tensor<3>| {
                let xa = x.clone().autodiff().require_grad();
                let y = (f(xa.clone(), kernel, stride) * weights.clone().autodiff()).sum();
                let g = y.backward();
                values(xa.grad(&g).expect("x has a gradient"))
            };
            let (g_ours, g_composed) = (grad(time_unfold), grad(time_unfold_composed));
            assert!(
                max_abs_diff(&g_ours, &g_composed) < 1e-5,
                "gradient differs for h{h} k{kernel} s{stride}"
            );
            assert!(g_ours.iter().any(|v| *v != 0.0));
        }
    }

    #[test]
    fn exp_without_libm_is_accurate_where_mish_uses_it() {
        let mut worst = 0f64;
        for i in -8700..=2000 {
            let x = i as f32 * 0.01;
            let (ours, libm) = (exp_approx(x) as f64, (x as f64).exp());
            worst = worst.max((ours - libm).abs() / libm);
        }
        assert!(worst < 1e-6, "relative error {worst}");
        assert_eq!(exp_approx(0.0), 1.0);
        assert!(exp_approx(-1000.0) < 1e-37 && exp_approx(1000.0) == exp_approx(20.0));
    }

    /// The fused GroupNorm + Mish against burn's composed ops (the U-Net's GroupNorm, then mish):
    /// values, and the gradients of a weighted sum with respect to x, γ and β.
    #[test]
    fn fused_group_norm_mish_equals_composed_forward_and_backward() {
        let device = Device::flex();
        for (b, h, c, groups) in [(3, 16, 32, 8), (2, 4, 16, 8), (1, 1, 8, 8), (2, 8, 12, 3)] {
            let x = ramp([b, h, c], &device) * 3.0 + 0.5;
            let ramp1 = |scale: f32| {
                let v: Vec<f32> = (0..c).map(|i| 1.0 + scale * (i as f32 - 3.0)).collect();
                Tensor::<1>::from_data(TensorData::new(v, [c]), &device)
            };
            let (gamma, beta) = (ramp1(0.1), ramp1(0.05) - 1.0);
            let weights = ramp([b, h, c], &device);
            let run = |fused: bool| {
                let xa = x.clone().autodiff().require_grad();
                let ga = gamma.clone().autodiff().require_grad();
                let ba = beta.clone().autodiff().require_grad();
                let y = if fused {
                    assert!(on_flex(&xa), "flex runs the fused op");
                    group_norm_mish(xa.clone(), ga.clone(), ba.clone(), groups)
                } else {
                    group_norm_mish_composed(xa.clone(), ga.clone(), ba.clone(), groups)
                };
                let out = values(y.clone());
                let g = (y * weights.clone().autodiff()).sum().backward();
                (
                    out,
                    values(xa.grad(&g).unwrap()),
                    values(ga.grad(&g).unwrap()),
                    values(ba.grad(&g).unwrap()),
                )
            };
            let (ours, theirs) = (run(true), run(false));
            let what = format!("b{b} h{h} c{c} g{groups}");
            for (name, a, z) in [
                ("output", &ours.0, &theirs.0),
                ("dx", &ours.1, &theirs.1),
                ("dgamma", &ours.2, &theirs.2),
                ("dbeta", &ours.3, &theirs.3),
            ] {
                let scale = z.iter().fold(1f32, |m, v| m.max(v.abs()));
                let worst = max_abs_diff(a, z);
                assert!(worst <= 2e-5 * scale, "{what} {name}: differs by {worst}");
            }
        }
    }
}
