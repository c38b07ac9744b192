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
    run_ranges(&split_range(0..rows, threads), true, f)
}

/// `range` cut into at most `parts` contiguous, non-empty pieces of near-equal length (one
/// empty piece for an empty range).
pub fn split_range(range: std::ops::Range<usize>, parts: usize) -> Vec<std::ops::Range<usize>> {
    let n = range.len();
    let parts = parts.clamp(1, n.max(1));
    let pieces: Vec<_> = (0..parts)
        .map(|k| range.start + n * k / parts..range.start + n * (k + 1) / parts)
        .filter(|r| !r.is_empty())
        .collect();
    if pieces.is_empty() {
        // One empty share, so a caller always gets a result for an empty batch.
        std::iter::once(range.start..range.start).collect()
    } else {
        pieces
    }
}

/// Runs `f` on each of `ranges`, all at once (the first on this thread, the others on scoped
/// threads) when `concurrent`, else one after the other on this thread; results in order.
pub fn run_ranges<T: Send>(
    ranges: &[std::ops::Range<usize>],
    concurrent: bool,
    f: impl Fn(std::ops::Range<usize>) -> T + Sync,
) -> Vec<T> {
    match ranges {
        [] => vec![f(0..0)],
        [only] => vec![f(only.clone())],
        _ if !concurrent => ranges.iter().map(|r| f(r.clone())).collect(),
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
            // Named, so that `top -H` tells them apart (unnamed threads inherit the name of
            // the thread that started them).
            .thread_name(|i| format!("dpail-rayon-{i}"))
            .start_handler(|_| flush_denormals())
            .build_global();
    });
    // MXCSR is per thread: every thread that calls this gets the mode, even after the first.
    flush_denormals();
}

/// Sets FTZ (0x8000) and DAZ (0x0040) in this thread's MXCSR, for the thread's lifetime.
///
/// `_mm_setcsr` is deprecated because Rust (LLVM) assumes the default floating-point
/// environment everywhere: a changed MXCSR is not undefined in the memory-safety sense, but the
/// compiler may fold constant expressions with IEEE subnormals that the running code would have
/// flushed, so the same expression can give 0 at run time and 1e-39 when folded. The risk
/// accepted here is exactly that: values below 1.2e-38 may differ between folded and computed
/// paths. Nothing in this project branches on such values, and the runs' reproducibility is
/// checked end to end (the lockstep run's metrics line for line). The mode is set with
/// `ldmxcsr` in inline assembly, which Rust supports, on the threads that run the model (the
/// caller of [`init_cpu_threads`] and rayon's pool threads); other threads keep the default.
fn flush_denormals() {
    #[cfg(target_arch = "x86_64")]
    {
        let mut csr: u32 = 0;
        // SAFETY: stmxcsr stores the 4-byte MXCSR to `csr`, ldmxcsr loads it back with the two
        // mode bits set; the reserved bits are kept as read, so ldmxcsr cannot fault.
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack, preserves_flags));
            csr |= 0x8040;
            std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, preserves_flags, readonly));
        }
    }
}

#[cfg(test)]
mod tests {
    use std::hint::black_box;

    /// A product whose exact value is subnormal (1e-41), computed at run time.
    fn tiny() -> f32 {
        black_box(1e-20f32) * black_box(1e-21f32)
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn model_threads_flush_subnormals_and_others_do_not() {
        // A fresh thread has the default mode; one that called init_cpu_threads flushes. (The
        // pool threads' start handler is the same call, but another test of this binary may
        // have built rayon's global pool first.)
        let plain = std::thread::spawn(tiny).join().unwrap();
        assert!(plain > 0.0 && !plain.is_normal(), "{plain}");
        let mine = std::thread::spawn(|| {
            super::init_cpu_threads();
            tiny()
        })
        .join()
        .unwrap();
        assert_eq!(mine, 0.0);
    }
}
