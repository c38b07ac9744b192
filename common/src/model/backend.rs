//! Which burn backend runs the model. CPU: `flex` (pure Rust, SIMD + rayon), measured fastest
//! of the CPU backends that build here; GPUs: `wgpu` behind the cargo feature of that name.

use burn::tensor::Device;

#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("unknown backend '{0}' (known: {known})", known = available().join(", "))]
    Unknown(String),
}

/// Backend names this build can run.
pub fn available() -> Vec<&'static str> {
    let mut v = vec!["flex"];
    if cfg!(feature = "ndarray") {
        v.push("ndarray");
    }
    if cfg!(feature = "wgpu") {
        v.push("wgpu");
    }
    v
}

/// The device for a backend name (without autodiff; call `.autodiff()` to train).
pub fn device(name: &str) -> Result<Device, BackendError> {
    match name {
        "flex" | "cpu" => Ok(Device::flex()),
        // Deprecated upstream; built only to be measured against flex.
        #[cfg(feature = "ndarray")]
        #[allow(deprecated)]
        "ndarray" => Ok(Device::ndarray()),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(Device::wgpu(Default::default())),
        other => Err(BackendError::Unknown(other.to_string())),
    }
}

/// Sets up the CPU threads that run the model: the global rayon pool (which flex's GEMM uses)
/// and the calling thread get x86's flush-to-zero and denormals-are-zero modes. Subnormal
/// floats arise in the U-Net's activations and make every FMA that touches them ~100× slower
/// (measured: a DPAIL update 1.45× faster with them flushed); values below 1.2e-38 carry no
/// information for this model. Call once at start-up, before any tensor work; later calls and
/// a pool someone else built first are left alone.
pub fn init_cpu_threads() {
    use std::sync::Once;
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        flush_denormals();
        let _ = rayon::ThreadPoolBuilder::new()
            .start_handler(|_| flush_denormals())
            .build_global();
    });
    // MXCSR is per thread: every thread that calls this gets the mode, even after the first.
    flush_denormals();
}

fn flush_denormals() {
    #[cfg(target_arch = "x86_64")]
    #[allow(deprecated)] // _mm_setcsr is the only stable way to set FTZ/DAZ
    // SAFETY: sets two rounding-mode bits (FTZ 0x8000, DAZ 0x0040) of this thread's MXCSR;
    // no memory is touched and no other state changes.
    unsafe {
        use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
        _mm_setcsr(_mm_getcsr() | 0x8040);
    }
}
