//! The U-Net's custom operations on burn-flex, with hand-written backward passes: the matrix
//! products ([`blas`]: OpenBLAS or the `gemm` crate, or [`bf16`]'s kernel where a thread asks for it), the temporal convolutions' im2col and
//! GroupNorm + Mish ([`fused`]). [`reference`] holds their composed forms from burn's ops, which
//! other backends run and the kernels are tested against. The U-Net calls only this module's
//! entry points, which pick the kernel or the composed form by the tensor's device.

use burn::backend::DispatchDevice;
use burn::backend::flex::FlexTensor;
use burn::prelude::*;
use burn::tensor::DType;

pub mod bf16;
pub mod blas;
pub mod fused;
pub mod reference;

pub use bf16::{Precision, with_precision};
pub use blas::{matmul, sgemm};
pub use fused::{group_norm_mish, time_unfold, unfolded_len};

pub(crate) fn f32_slice(t: &FlexTensor) -> &[f32] {
    assert_eq!(t.dtype(), DType::F32, "the fused ops run on f32 tensors");
    t.as_slice::<f32>().expect("contiguous after to_contiguous")
}

pub(crate) fn on_flex<const D: usize>(x: &Tensor<D>) -> bool {
    matches!(
        x.device().without_autodiff().as_dispatch(),
        DispatchDevice::Flex(_)
    )
}
