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

/// Splits `0..rows` into at most `threads` contiguous, non-empty shares and runs `f` on each,
/// the first on this thread and the others on scoped threads; results come back in order.
/// Used where a batch's passes are below burn-flex's threading threshold (256 Ki elements),
/// so that one pass alone would leave the other cores idle.
pub fn run_shares<T: Send>(
    rows: usize,
    threads: usize,
    f: impl Fn(std::ops::Range<usize>) -> T + Sync,
) -> Vec<T> {
    let threads = threads.clamp(1, rows.max(1));
    let ranges: Vec<std::ops::Range<usize>> = (0..threads)
        .map(|k| rows * k / threads..rows * (k + 1) / threads)
        .filter(|r| !r.is_empty())
        .collect();
    match ranges.as_slice() {
        [] => vec![f(0..0)],
        [only] => vec![f(only.clone())],
        [first, rest @ ..] => std::thread::scope(|scope| {
            let f = &f;
            let handles: Vec<_> = rest
                .iter()
                .map(|r| {
                    let r = r.clone();
                    scope.spawn(move || {
                        init_cpu_threads();
                        IN_SHARE.set(true);
                        f(r)
                    })
                })
                .collect();
            let was = IN_SHARE.replace(true);
            let first = f(first.clone());
            IN_SHARE.set(was);
            let mut out = vec![first];
            out.extend(
                handles
                    .into_iter()
                    .map(|h| h.join().expect("a share panicked")),
            );
            out
        }),
    }
}

thread_local! {
    static IN_SHARE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether this thread runs one of several shares of [`run_shares`] right now: each share then
/// has a core to itself, so its matrix products gain nothing from being split further.
pub fn in_parallel_share() -> bool {
    IN_SHARE.get()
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
