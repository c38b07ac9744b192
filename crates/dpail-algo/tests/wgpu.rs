//! burn-wgpu runs the same model code as the CPU backend: one DPAIL update and one sampling
//! loop on a wgpu device (Mesa's lavapipe on a CPU-only machine) agree with flex on the same
//! weights. Built only with `--features wgpu`; skipped where no wgpu adapter exists.
#![cfg(feature = "wgpu")]

use burn::prelude::*;
use dpail_algo::objective::Windows;
use dpail_algo::{DpailConfig, GeneratedOldError, Trainer};
use dpail_model::checkpoint::{net_from_bytes, weights_to_bytes};
use dpail_model::{DiffusionPolicy, ModelConfig, Normalizer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn wgpu_device() -> Option<Device> {
    std::panic::catch_unwind(|| {
        let d = Device::wgpu(Default::default());
        // Touch the device: creating it is lazy.
        let _ = Tensor::<1>::ones([2], &d).sum().into_data();
        d
    })
    .ok()
}

#[test]
fn one_update_and_one_sampling_loop_match_flex() {
    let Some(gpu) = wgpu_device() else {
        eprintln!("no wgpu adapter (install mesa-vulkan-drivers for lavapipe); skipping");
        return;
    };
    // One tiny shape: every new shape costs shader compilation on lavapipe.
    let cfg = ModelConfig {
        obs_dim: 2,
        act_dim: 2,
        horizon: 4,
        dim: 8,
        dim_mults: vec![1, 2],
        steps: 5,
        ..ModelConfig::default()
    };
    let cpu = Device::flex();
    cpu.seed(3);
    let flex = DiffusionPolicy::new(cfg.clone(), Normalizer::identity(4), &cpu);
    let mut on_gpu = DiffusionPolicy::new(cfg.clone(), Normalizer::identity(4), &gpu);
    on_gpu.net = net_from_bytes(&cfg, &weights_to_bytes(&flex.net), &gpu).unwrap();

    let states = vec![0.3f32, -0.2, 0.5, 0.1];
    let a = flex.sample_windows(&states, 1.0, &mut ChaCha8Rng::seed_from_u64(1));
    let b = on_gpu.sample_windows(&states, 1.0, &mut ChaCha8Rng::seed_from_u64(1));
    let worst = dpail_model::max_abs_diff(&a, &b);
    assert!(
        worst < 1e-3,
        "sampling differs between flex and wgpu by {worst}"
    );

    let dcfg = DpailConfig {
        generated_old_error: GeneratedOldError::Raw,
        ..DpailConfig::default()
    };
    let data: Vec<f32> = (0..8 * 4 * 4)
        .map(|i| ((i % 13) as f32 / 6.5) - 1.0)
        .collect();
    let (ex, gen_) = data.split_at(4 * 4 * 4);
    let mut tc = Trainer::new(&flex, dcfg.clone(), &cpu);
    let mut tg = Trainer::new(&on_gpu, dcfg, &gpu);
    let sc = tc.dpail_step(
        Windows { data: ex, count: 4 },
        Windows {
            data: gen_,
            count: 4,
        },
    );
    let sg = tg.dpail_step(
        Windows { data: ex, count: 4 },
        Windows {
            data: gen_,
            count: 4,
        },
    );
    assert!(
        (sc.loss - sg.loss).abs() < 1e-4,
        "loss flex {} vs wgpu {}",
        sc.loss,
        sg.loss
    );
    // The backward pass sums in another order on the GPU, and GroupNorm over one channel of
    // four steps amplifies that: agree to 2 %.
    assert!(
        (sc.grad_norm - sg.grad_norm).abs() < 0.02 * sc.grad_norm,
        "{sc:?} vs {sg:?}"
    );
    let after = tg.evaluate(
        Windows { data: ex, count: 4 },
        Windows {
            data: gen_,
            count: 4,
        },
        5,
    );
    assert!(after.loss.is_finite());
}
