//! The products' operation count behind the benchmark's GFLOP/s. In a test binary of its own:
//! the count is global, and products of tests running beside it would add to it.

use burn::prelude::*;
use dpail_model::backend::run_shares;
use dpail_model::ops::blas::{count_flops, openblas};
use dpail_model::ops::{Precision, bf16, matmul, with_precision};

#[test]
fn products_are_counted_forward_and_backward_on_every_share() {
    // The custom op (the one that counts) runs a share's products where OpenBLAS is loaded, or
    // where the thread asked for bf16.
    let precision = if openblas() {
        Precision::Fp32
    } else if bf16::available() {
        Precision::Bf16
    } else {
        eprintln!("skipped: neither OpenBLAS nor AVX-512 BF16 here (the test checks nothing)");
        return;
    };
    let (m, k, n) = (64usize, 96usize, 40usize);
    let device = Device::flex().autodiff();
    let ramp = |shape: [usize; 2], seed: usize| {
        let v: Vec<f32> = (0..shape[0] * shape[1])
            .map(|i| ((i * 7 + seed) % 23) as f32 / 11.0 - 1.0)
            .collect();
        Tensor::<2>::from_data(TensorData::new(v, shape), &device)
    };
    let one = (2 * m * k * n) as u64;
    let (forward, counted) = count_flops(|| {
        run_shares(2, 2, |_| {
            with_precision(precision, || {
                let a = ramp([m, k], 1).require_grad();
                let b = ramp([k, n], 2).require_grad();
                let c = matmul(a.clone(), b.clone());
                let (grads, backward) = count_flops(|| c.sum().backward());
                assert!(a.grad(&grads).is_some() && b.grad(&grads).is_some());
                backward
            })
        })
    });
    // Each share: one forward product, and its backward's two (dA = dC·Bᵀ, dB = Aᵀ·dC), each
    // of m·k·n multiply-adds. The inner counts see their own and the other share's backward.
    assert_eq!(counted, 2 * 3 * one, "the shares' products");
    assert!(
        forward.iter().all(|&b| b >= 2 * one && b <= 5 * one),
        "{forward:?}"
    );
    // An elementwise operation is not a product, and nothing counts outside a count.
    let x = ramp([m, k], 3);
    let (_, none) = count_flops(|| (x.clone() * 2.0 + 1.0).into_data());
    assert_eq!(none, 0);
}
