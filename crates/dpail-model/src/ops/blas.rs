//! The U-Net's matrix products as one custom operation, `op(a)·op(b)` with either operand
//! transposed, so that the forward products and both products of every backward run in the
//! same kernel. With the cargo feature `openblas`, on a thread that has a core to itself, that
//! kernel is OpenBLAS's `sgemm`, loaded at run time from the library scripts/setup.sh installs
//! (the scipy-openblas32 wheel's). On one core here, burn-flex's `gemm` crate reached 55–90
//! GFLOP/s on this model's shapes and OpenBLAS 82–129, the widest gaps being the weight
//! gradients' transposed products (docs/results.md, "OpenBLAS"). Elsewhere, or without the
//! library, flex runs its own matmul; other backends (wgpu) never reach this module's op.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Flex, backend_extension};
use burn::prelude::*;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

#[backend_extension(Flex, Autodiff)]
pub trait MatmulOps: Backend {
    /// op(a)·op(b) for 2-D tensors, where op transposes the operands whose flag is set:
    /// (m, k)·(k, n) → (m, n) after the transposes.
    fn matmul_t(
        a: FloatTensor<Self>,
        b: FloatTensor<Self>,
        trans_a: bool,
        trans_b: bool,
    ) -> FloatTensor<Self>;
}

fn dims2(shape: &[usize], what: &str) -> [usize; 2] {
    match shape {
        &[r, c] => [r, c],
        other => panic!("{what}: expected a 2-D tensor, got shape {other:?}"),
    }
}

/// (m, k, n) of op(a)·op(b), checking that the inner dimensions agree.
fn product_dims(a: [usize; 2], b: [usize; 2], trans_a: bool, trans_b: bool) -> [usize; 3] {
    let (m, k) = if trans_a { (a[1], a[0]) } else { (a[0], a[1]) };
    let (kb, n) = if trans_b { (b[1], b[0]) } else { (b[0], b[1]) };
    assert_eq!(
        k,
        kb,
        "matmul_t: inner dimensions differ ({a:?}{} · {b:?}{})",
        if trans_a { "ᵀ" } else { "" },
        if trans_b { "ᵀ" } else { "" }
    );
    [m, k, n]
}

#[cfg(feature = "openblas")]
mod openblas {
    use std::os::raw::c_int;
    use std::sync::OnceLock;

    const ROW_MAJOR: c_int = 101;
    const NO_TRANS: c_int = 111;
    const TRANS: c_int = 112;

    type Sgemm = unsafe extern "C" fn(
        c_int,
        c_int,
        c_int,
        c_int,
        c_int,
        c_int,
        f32,
        *const f32,
        c_int,
        *const f32,
        c_int,
        f32,
        *mut f32,
        c_int,
    );
    type SetNumThreads = unsafe extern "C" fn(c_int);
    type GetConfig = unsafe extern "C" fn() -> *const std::os::raw::c_char;
    type GetParallel = unsafe extern "C" fn() -> c_int;
    type GetCorename = unsafe extern "C" fn() -> *const std::os::raw::c_char;

    struct Lib {
        sgemm: Sgemm,
        /// The kernel family OpenBLAS chose (its `openblas_get_corename`, e.g. `SkylakeX`).
        core: String,
        // Keeps the library mapped for as long as `sgemm` may be called (the whole process).
        _lib: libloading::Library,
    }

    static LIB: OnceLock<Option<Lib>> = OnceLock::new();

    /// The library's file name in scripts/setup.sh's install and in the container image.
    const FILE: &str = "libscipy_openblas.so";

    /// Where the library is: `DPAIL_OPENBLAS` (a path, used even if missing so that its load
    /// error names it; `off`: none; empty counts as unset), else the first that exists of
    /// `FILE` beside the executable (in its folder or in `../lib`, as the container image and
    /// any relocated install lay it out) and what scripts/setup.sh installed for this build.
    /// When none exists, the error lists every place looked.
    fn path() -> Result<Option<std::path::PathBuf>, String> {
        match std::env::var_os("DPAIL_OPENBLAS").filter(|v| !v.is_empty()) {
            Some(v) if v == "off" => Ok(None),
            Some(v) => Ok(Some(v.into())),
            None => {
                let mut c = Vec::new();
                if let Some(dir) = std::env::current_exe()
                    .ok()
                    .and_then(|e| e.parent().map(std::path::Path::to_path_buf))
                {
                    c.push(dir.join(FILE));
                    c.push(dir.join("../lib").join(FILE));
                }
                c.push(env!("DPAIL_OPENBLAS_LIB").into());
                match c.iter().find(|p| p.is_file()) {
                    Some(p) => Ok(Some(p.clone())),
                    None => {
                        let looked: Vec<String> =
                            c.iter().map(|p| p.display().to_string()).collect();
                        Err(format!("{FILE} in none of {}", looked.join(", ")))
                    }
                }
            }
        }
    }

    /// `name` with the scipy-openblas32 wheel's `scipy_` prefix, else plain (a stock build).
    ///
    /// # Safety
    /// `T` must be the symbol's C signature.
    unsafe fn symbol<T: Copy>(lib: &libloading::Library, name: &str) -> Option<T> {
        let get = |n: String| {
            // SAFETY: the caller vouches for T; the name is NUL-terminated.
            unsafe { lib.get::<T>(format!("{n}\0").as_bytes()).map(|s| *s).ok() }
        };
        get(format!("scipy_{name}")).or_else(|| get(name.to_string()))
    }

    fn load() -> Option<Lib> {
        let path = match path() {
            Ok(Some(p)) => p,
            Ok(None) => return None,
            Err(looked) => {
                // Results are the same without it, only slower: say so, and where it looked.
                tracing::warn!(
                    "OpenBLAS not found ({looked}; set DPAIL_OPENBLAS to its path); the model uses burn-flex's matrix products"
                );
                return None;
            }
        };
        // SAFETY: loading runs the library's initialisers (OpenBLAS's: CPU detection, buffer
        // set-up), and the symbols are looked up with the C signatures of the CBLAS and OpenBLAS
        // headers. The scipy-openblas32 wheel prefixes them with `scipy_`; a stock libopenblas
        // (DPAIL_OPENBLAS=/usr/lib/.../libopenblas.so.0) has them plain.
        unsafe {
            let lib = match libloading::Library::new(&path) {
                Ok(lib) => lib,
                Err(e) => {
                    tracing::warn!(
                        "OpenBLAS not loaded ({}: {e}); the model uses burn-flex's matrix products",
                        path.display()
                    );
                    return None;
                }
            };
            // Function pointers copied out of the symbols stay valid while `lib` is kept.
            let sgemm = symbol::<Sgemm>(&lib, "cblas_sgemm");
            let threads = symbol::<SetNumThreads>(&lib, "openblas_set_num_threads");
            let config = symbol::<GetConfig>(&lib, "openblas_get_config");
            let parallel = symbol::<GetParallel>(&lib, "openblas_get_parallel");
            let corename = symbol::<GetCorename>(&lib, "openblas_get_corename");
            let (Some(sgemm), Some(threads), Some(config), Some(parallel)) =
                (sgemm, threads, config, parallel)
            else {
                tracing::warn!(
                    "{} lacks cblas_sgemm, openblas_set_num_threads, openblas_get_config or \
                     openblas_get_parallel; not using it",
                    path.display()
                );
                return None;
            };
            // The signature above passes C ints: an ILP64 build (64-bit integers) would read
            // garbage dimensions. And an OpenMP build (parallel = 2) would start its own thread
            // team beside the data-parallel shares; pthreads (1) or sequential (0) builds obey
            // set_num_threads(1) below.
            let cfg_ptr = config();
            let described = if cfg_ptr.is_null() {
                String::new()
            } else {
                std::ffi::CStr::from_ptr(cfg_ptr)
                    .to_string_lossy()
                    .into_owned()
            };
            let mode = parallel();
            if described.contains("USE64BITINT") || !(0..=1).contains(&mode) {
                tracing::warn!(
                    "{} is not a 32-bit-integer pthreads or sequential OpenBLAS ({described}, \
                     parallel mode {mode}); not using it",
                    path.display()
                );
                return None;
            }
            // Each product runs on the thread that calls it: the data-parallel shares already
            // fill the cores, and OpenBLAS's own pool beside them would oversubscribe them.
            threads(1);
            let core = corename
                .map(|f| f())
                .filter(|p| !p.is_null())
                .map(|p| std::ffi::CStr::from_ptr(p).to_string_lossy().into_owned())
                .unwrap_or_default();
            tracing::debug!(
                "OpenBLAS loaded from {} ({described}, {core} kernels)",
                path.display()
            );
            Some(Lib {
                sgemm,
                core,
                _lib: lib,
            })
        }
    }

    /// Whether the library is loaded (loading it on first use).
    pub fn available() -> bool {
        LIB.get_or_init(load).is_some()
    }

    /// The kernel family of the loaded library (loading it on first use).
    pub fn core() -> Option<&'static str> {
        LIB.get_or_init(load).as_ref().map(|l| l.core.as_str())
    }

    fn int(v: usize) -> c_int {
        c_int::try_from(v).expect("matrix dimension fits a C int")
    }

    /// Products with fewer rows or a shorter inner dimension run on burn-flex's `gemm`.
    pub const MIN_DIM: usize = 16;

    /// c ← op(a)·op(b) + beta·c (m × n, row-major), on this thread. Callers check
    /// [`available`] first.
    pub fn sgemm(
        a: &[f32],
        trans_a: bool,
        b: &[f32],
        trans_b: bool,
        c: &mut [f32],
        mkn: [usize; 3],
        beta: f32,
    ) {
        let lib = LIB
            .get_or_init(load)
            .as_ref()
            .expect("sgemm called without OpenBLAS loaded (check available() first)");
        let [m, k, n] = mkn;
        assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
        let lda = if trans_a { m } else { k };
        let ldb = if trans_b { k } else { n };
        // SAFETY: a holds op(a)'s m × k elements (k × m when stored transposed), b its k × n
        // and c m × n, as asserted, all row-major with the leading dimensions passed; with
        // beta = 0 sgemm writes c without reading it.
        unsafe {
            (lib.sgemm)(
                ROW_MAJOR,
                if trans_a { TRANS } else { NO_TRANS },
                if trans_b { TRANS } else { NO_TRANS },
                int(m),
                int(n),
                int(k),
                1.0,
                a.as_ptr(),
                int(lda),
                b.as_ptr(),
                int(ldb),
                beta,
                c.as_mut_ptr(),
                int(n),
            )
        }
    }
}

/// The fewest rows a product needs to go to the bf16 kernel (a batch-1 sampling step's products
/// stay fp32); it also needs a tile's 32 columns: with 16 (the quick maze model's first level)
/// half of every tile is padding and OpenBLAS is faster (37 against 60 GFLOP/s on one core).
const MIN_BF16_ROWS: usize = 16;

/// Where [`pin_openblas_kernels`] set OpenBLAS's kernel family and what it replaced.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KernelPin {
    /// The `OPENBLAS_CORETYPE` now set.
    pub core: String,
    /// A different value the environment had, now replaced.
    pub replaced: Option<String>,
}

/// Sets `OPENBLAS_CORETYPE` for the OpenBLAS library this process loads: the value of
/// `DPAIL_OPENBLAS_CORETYPE` if set, else the family the CPU's instructions allow,
/// `SkylakeX` (its AVX-512 kernels) with AVX-512 F, CD, BW, DQ and VL, `Haswell` (AVX2) with
/// AVX2 and FMA; elsewhere it leaves the library to choose. Returns what it set.
///
/// Why: the kernels differ in speed and in rounding, and the library's own choice depends on
/// what it makes of the CPU's family and model and on an `OPENBLAS_CORETYPE` meant for the
/// host's other OpenBLAS users. This project's hosts set `OPENBLAS_CORETYPE=Haswell` for
/// everything, so on their AVX-512 CPUs the update ran AVX2 products: a Diffusion-BC step of the
/// quick maze config measurably slower (docs/results.md, "OpenBLAS's kernels"), and a run rounded
/// differently on a host without the variable. Choosing from the instructions alone makes a
/// seed's run round the same on every host of one instruction set, and fast on each.
///
/// # Safety
/// It sets an environment variable, which races with any other thread reading or writing the
/// environment: call it at the start of `main`, before any thread is started (OpenBLAS reads
/// the variable when it is loaded, at the first product).
pub unsafe fn pin_openblas_kernels() -> Option<KernelPin> {
    #[cfg(all(feature = "openblas", target_arch = "x86_64"))]
    {
        use std::arch::is_x86_feature_detected as has;
        let chosen = std::env::var("DPAIL_OPENBLAS_CORETYPE")
            .ok()
            .filter(|v| !v.is_empty());
        let core = chosen.or_else(|| {
            if has!("avx512f")
                && has!("avx512cd")
                && has!("avx512bw")
                && has!("avx512dq")
                && has!("avx512vl")
            {
                Some("SkylakeX".to_string())
            } else if has!("avx2") && has!("fma") {
                Some("Haswell".to_string())
            } else {
                None
            }
        })?;
        let before = std::env::var("OPENBLAS_CORETYPE").ok();
        // SAFETY: the caller runs this before any other thread exists.
        unsafe { std::env::set_var("OPENBLAS_CORETYPE", &core) };
        let replaced = before.filter(|b| !b.eq_ignore_ascii_case(&core));
        Some(KernelPin { core, replaced })
    }
    #[cfg(not(all(feature = "openblas", target_arch = "x86_64")))]
    None
}

/// The kernel family OpenBLAS runs (its `openblas_get_corename`, e.g. `SkylakeX`, `Haswell`),
/// or `None` where flex's products do not run on OpenBLAS. For benchmarks' records.
pub fn openblas_core() -> Option<&'static str> {
    #[cfg(feature = "openblas")]
    return openblas::core();
    #[cfg(not(feature = "openblas"))]
    None
}

/// Whether flex's products run on OpenBLAS (where a thread owns a core): built with the
/// `openblas` feature and the library found (loaded on the first call).
pub fn openblas() -> bool {
    #[cfg(feature = "openblas")]
    return openblas::available();
    #[cfg(not(feature = "openblas"))]
    false
}

/// Whether [`count_flops`] is running somewhere (products then add their operations).
static COUNTING: AtomicUsize = AtomicUsize::new(0);
/// Operations of the products seen while counting.
static FLOPS: AtomicU64 = AtomicU64::new(0);

/// Runs `f` and returns, beside its result, the floating-point operations (2·m·k·n each) of
/// the products that went through this module's op on any thread meanwhile: the convolutions'
/// and up-sampling's products, forward and both of every backward (not the time embedding's
/// linear layers, norms or activations, under 1 % of an update on the benchmark's shapes).
/// Products flex runs itself (no OpenBLAS and fp32: [`matmul`] then takes burn's path) are not
/// counted, so a zero count means "not measured". For benchmarks' GFLOP/s; nested or
/// concurrent counts share one total.
pub fn count_flops<T>(f: impl FnOnce() -> T) -> (T, u64) {
    struct Stop;
    impl Drop for Stop {
        fn drop(&mut self) {
            COUNTING.fetch_sub(1, Ordering::SeqCst);
        }
    }
    let before = FLOPS.load(Ordering::SeqCst);
    COUNTING.fetch_add(1, Ordering::SeqCst);
    let out = {
        let _stop = Stop;
        f()
    };
    (out, FLOPS.load(Ordering::SeqCst) - before)
}

impl MatmulOps for Flex {
    fn matmul_t(a: FlexTensor, b: FlexTensor, trans_a: bool, trans_b: bool) -> FlexTensor {
        // Checks the shapes on every path, so a bad product fails the same way in every build.
        let mkn = product_dims(
            dims2(a.layout().shape(), "matmul_t"),
            dims2(b.layout().shape(), "matmul_t"),
            trans_a,
            trans_b,
        );
        if COUNTING.load(Ordering::Relaxed) > 0 {
            let [m, k, n] = mkn;
            FLOPS.fetch_add(2 * (m * k * n) as u64, Ordering::Relaxed);
        }
        // bf16 operands where this thread asked for them (`dpail.precision`), on every product
        // big enough to fill a tile's rows and columns.
        if let [m, k, n] = mkn
            && super::bf16::active()
            && m >= MIN_BF16_ROWS
            && n >= super::bf16::NR
        {
            return product(a, b, [m, n], |a, b, out| {
                super::bf16::gemm(a, trans_a, b, trans_b, out, [m, k, n])
            });
        }
        // OpenBLAS, single-threaded, where this thread has a core to itself, except on
        // few-row products, where `gemm` wins (a (4, 1280)·(1280, 256) took OpenBLAS twice as
        // long).
        #[cfg(feature = "openblas")]
        if let [m, k, n] = mkn
            && m >= openblas::MIN_DIM
            && k >= openblas::MIN_DIM
            && openblas_here()
        {
            return product(a, b, [m, n], |a, b, out| {
                openblas::sgemm(a, trans_a, b, trans_b, out, [m, k, n], 0.0)
            });
        }
        #[cfg(not(feature = "openblas"))]
        let _ = mkn;
        use burn::backend::ops::FloatTensorOps;
        let a = if trans_a { Flex::float_transpose(a) } else { a };
        let b = if trans_b { Flex::float_transpose(b) } else { b };
        Flex::float_matmul(a, b)
    }
}

/// The m × n tensor `kernel(a, b, out)` writes, on contiguous copies of the operands.
fn product(
    a: FlexTensor,
    b: FlexTensor,
    [m, n]: [usize; 2],
    kernel: impl FnOnce(&[f32], &[f32], &mut [f32]),
) -> FlexTensor {
    let (a, b) = (a.to_contiguous(), b.to_contiguous());
    let mut out = vec![0f32; m * n];
    kernel(super::f32_slice(&a), super::f32_slice(&b), &mut out);
    FlexTensor::from_data(TensorData::new(out, [m, n]))
}

#[derive(Debug)]
struct MatmulT;

impl<B: Backend + MatmulOps> Backward<B, 2> for MatmulT {
    /// (a, b, trans_a, trans_b)
    type State = (B::FloatTensorPrimitive, B::FloatTensorPrimitive, bool, bool);

    /// With C = op(A)·op(B): dA = dC·op(B)ᵀ (stored transposed: op(B)·dCᵀ) and
    /// dB = op(A)ᵀ·dC (stored transposed: dCᵀ·op(A)), each one product of the same kernel.
    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_a, node_b] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (a, b, ta, tb) = ops.state;
        if let Some(node) = node_a {
            let da = if ta {
                B::matmul_t(b.clone(), grad.clone(), tb, true)
            } else {
                B::matmul_t(grad.clone(), b.clone(), false, !tb)
            };
            grads.register::<B>(node.id, da);
        }
        if let Some(node) = node_b {
            let db = if tb {
                B::matmul_t(grad, a, true, ta)
            } else {
                B::matmul_t(a, grad, !ta, false)
            };
            grads.register::<B>(node.id, db);
        }
    }
}

impl<B: Backend + MatmulOps, C: CheckpointStrategy> MatmulOps for Autodiff<B, C> {
    fn matmul_t(
        a: FloatTensor<Self>,
        b: FloatTensor<Self>,
        trans_a: bool,
        trans_b: bool,
    ) -> FloatTensor<Self> {
        let prep = MatmulT
            .prepare::<C>([a.node(), b.node()])
            .compute_bound()
            .stateful();
        let (a, b) = (a.into_primitive(), b.into_primitive());
        match prep {
            OpsKind::Tracked(prep) => prep.finish(
                (a.clone(), b.clone(), trans_a, trans_b),
                B::matmul_t(a, b, trans_a, trans_b),
            ),
            OpsKind::UnTracked(prep) => prep.finish(B::matmul_t(a, b, trans_a, trans_b)),
        }
    }
}

/// c ← op(a)·op(b) + beta·c on row-major slices, on the calling thread: OpenBLAS's `sgemm`
/// where the library is loaded, else the `gemm` crate (single-threaded). For small networks
/// trained without burn's graph (the SAC experts' MLPs), where each product is a few hundred
/// microseconds and dispatch would dominate. `mkn` = (m, k, n) of op(a) (m × k) · op(b) (k × n).
pub fn sgemm(
    a: &[f32],
    trans_a: bool,
    b: &[f32],
    trans_b: bool,
    c: &mut [f32],
    mkn: [usize; 3],
    beta: f32,
) {
    let [m, k, n] = mkn;
    assert!(
        a.len() >= m * k && b.len() >= k * n && c.len() >= m * n,
        "sgemm: slices shorter than (m, k, n) = {mkn:?} needs"
    );
    if m == 0 || n == 0 {
        return;
    }
    #[cfg(feature = "openblas")]
    if openblas() {
        openblas::sgemm(a, trans_a, b, trans_b, c, mkn, beta);
        return;
    }
    // Row-major strides of op(x): element (i, j) of a row-major r × c matrix is at i·c + j;
    // transposed, at j·rows_stored + i.
    let (a_rs, a_cs) = if trans_a {
        (1, m as isize)
    } else {
        (k as isize, 1)
    };
    let (b_rs, b_cs) = if trans_b {
        (1, k as isize)
    } else {
        (n as isize, 1)
    };
    // SAFETY: the asserts above bound every index the strides reach: op(a) spans m·k elements
    // of `a`, op(b) k·n of `b` and the output m·n of `c`; `c` is borrowed mutably, so it
    // aliases neither input. gemm computes dst ← alpha·dst + beta·lhs·rhs, reading dst only
    // when read_dst is set.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            beta != 0.0,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            beta,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// Whether this thread's products go to OpenBLAS: it has a core to itself (one of several
/// data-parallel shares, or a one-thread pool) and the library is loaded. Elsewhere burn-flex's
/// `gemm` spreads one product over rayon's pool, which beat OpenBLAS split by rows (each block
/// packs b again).
fn openblas_here() -> bool {
    (crate::backend::in_parallel_share() || rayon::current_num_threads() < 2) && openblas()
}

/// a·b for 2-D tensors: the custom op where this thread's products go to OpenBLAS or the bf16
/// kernel, burn's matmul elsewhere (the custom op's dispatch costs a few microseconds per call,
/// which a batch-1 forward notices).
pub fn matmul(a: Tensor<2>, b: Tensor<2>) -> Tensor<2> {
    if (openblas_here() || super::bf16::active()) && super::on_flex(&a) {
        Tensor::from_dispatch(<burn::backend::Dispatch as MatmulOps>::matmul_t(
            a.into_dispatch(),
            b.into_dispatch(),
            false,
            false,
        ))
    } else {
        a.matmul(b)
    }
}

/// op(a)·op(b) through the custom op on flex (whatever its kernel), for tests.
#[cfg(test)]
fn matmul_t(a: Tensor<2>, b: Tensor<2>, trans_a: bool, trans_b: bool) -> Tensor<2> {
    Tensor::from_dispatch(<burn::backend::Dispatch as MatmulOps>::matmul_t(
        a.into_dispatch(),
        b.into_dispatch(),
        trans_a,
        trans_b,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::max_abs_diff;

    fn diff(a: Tensor<2>, b: Tensor<2>) -> f32 {
        let v = |t: Tensor<2>| -> Vec<f32> { t.into_data().try_to_vec().unwrap() };
        max_abs_diff(&v(a), &v(b))
    }

    fn ramp(shape: [usize; 2], seed: usize, device: &Device) -> Tensor<2> {
        let n = shape[0] * shape[1];
        let v: Vec<f32> = (0..n)
            .map(|i| (((i + seed) * 7919 % 1000) as f32 / 500.0) - 1.0)
            .collect();
        Tensor::from_data(TensorData::new(v, shape), device)
    }

    /// Runs `f` as one of two data-parallel shares, where OpenBLAS builds take the OpenBLAS
    /// path (elsewhere the custom op runs burn-flex's own matmul).
    fn in_share<T: Send>(f: impl Fn() -> T + Sync) -> T {
        crate::backend::run_shares(2, 2, |_| {
            assert!(crate::backend::in_parallel_share());
            f()
        })
        .remove(0)
    }

    #[test]
    fn every_transpose_combination_matches_burns_matmul() {
        in_share(every_transpose_combination);
        every_transpose_combination();
    }

    fn every_transpose_combination() {
        let device = Device::flex();
        // Sizes on both sides of the few-row cut-off (`MIN_DIM`) and odd ones.
        for (m, k, n) in [(3, 5, 7), (1000, 130, 70), (37, 1, 9), (48, 300, 17)] {
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let a = ramp(if ta { [k, m] } else { [m, k] }, 1, &device);
                let b = ramp(if tb { [n, k] } else { [k, n] }, 2, &device);
                let opa = if ta { a.clone().transpose() } else { a.clone() };
                let opb = if tb { b.clone().transpose() } else { b.clone() };
                let want = opa.matmul(opb);
                let got = matmul_t(a, b, ta, tb);
                assert_eq!(got.dims(), [m, n]);
                let scale = k as f32;
                assert!(
                    diff(got, want) < 1e-5 * scale,
                    "({m}, {k}, {n}), transposes {ta} {tb}"
                );
            }
        }
    }

    #[test]
    fn gradients_match_burns_matmul() {
        in_share(gradients_match);
        gradients_match();
    }

    fn gradients_match() {
        let device = Device::flex().autodiff();
        let (m, k, n) = (48, 20, 12);
        let weights = ramp([m, n], 3, &device);
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            let grads_of = |custom: bool| {
                let a = ramp(if ta { [k, m] } else { [m, k] }, 1, &device).require_grad();
                let b = ramp(if tb { [n, k] } else { [k, n] }, 2, &device).require_grad();
                let c = if custom {
                    matmul_t(a.clone(), b.clone(), ta, tb)
                } else {
                    let opa = if ta { a.clone().transpose() } else { a.clone() };
                    let opb = if tb { b.clone().transpose() } else { b.clone() };
                    opa.matmul(opb)
                };
                // A non-uniform upstream gradient, so a swapped operand would show.
                let g = (c * weights.clone()).sum().backward();
                (a.grad(&g).unwrap(), b.grad(&g).unwrap())
            };
            let (da, db) = grads_of(true);
            let (da0, db0) = grads_of(false);
            assert_eq!(da.dims(), da0.dims());
            assert_eq!(db.dims(), db0.dims());
            assert!(diff(da, da0) < 1e-4, "dA, transposes {ta} {tb}");
            assert!(diff(db, db0) < 1e-4, "dB, transposes {ta} {tb}");
        }
    }

    /// With bf16 asked for on a thread, the op's forward and both backward products run on the
    /// bf16 kernel: close to fp32 (bf16's 8-bit mantissa), yet not equal to it, which shows
    /// the kernel ran. Tiny products stay fp32 (below the tile's size).
    #[test]
    fn bf16_products_and_gradients_stay_close_to_fp32() {
        if !super::super::bf16::available() {
            eprintln!("skipped: no AVX-512 BF16 here (the test checks nothing)");
            return;
        }
        use super::super::bf16::{Precision, with_precision};
        let device = Device::flex().autodiff();
        let (m, k, n) = (64, 96, 40);
        let weights = ramp([m, n], 3, &device);
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            let run = |p: Precision| {
                with_precision(p, || {
                    let a = ramp(if ta { [k, m] } else { [m, k] }, 1, &device).require_grad();
                    let b = ramp(if tb { [n, k] } else { [k, n] }, 2, &device).require_grad();
                    let c = matmul_t(a.clone(), b.clone(), ta, tb);
                    let g = (c.clone() * weights.clone()).sum().backward();
                    (c.inner(), a.grad(&g).unwrap(), b.grad(&g).unwrap())
                })
            };
            let (c, da, db) = run(Precision::Bf16);
            let (c0, da0, db0) = run(Precision::Fp32);
            let rel = |x: Tensor<2>, y: Tensor<2>| {
                let scale: f32 = y.clone().abs().max().into_scalar();
                diff(x, y) / scale
            };
            for (what, r) in [
                ("c", rel(c, c0)),
                ("dA", rel(da, da0)),
                ("dB", rel(db, db0)),
            ] {
                assert!(
                    r < 2e-2 && r > 1e-6,
                    "{what}, transposes {ta} {tb}: relative {r}"
                );
            }
        }
        let tiny = with_precision(Precision::Bf16, || {
            matmul_t(
                ramp([4, 8], 1, &Device::flex()),
                ramp([8, 4], 2, &Device::flex()),
                false,
                false,
            )
        });
        let tiny0 = matmul_t(
            ramp([4, 8], 1, &Device::flex()),
            ramp([8, 4], 2, &Device::flex()),
            false,
            false,
        );
        assert!(diff(tiny, tiny0) < 1e-6, "a 4 × 4 product stays fp32");
    }

    /// The test command installs the library (scripts/setup.sh), so there this build must use
    /// it; a build without the file (or run with DPAIL_OPENBLAS set) only checks the fallback.
    #[test]
    fn openblas_is_used_where_setup_installed_it() {
        let installed = std::path::Path::new(env!("DPAIL_OPENBLAS_LIB")).is_file();
        if cfg!(feature = "openblas") && installed && std::env::var_os("DPAIL_OPENBLAS").is_none() {
            assert!(
                openblas(),
                "{} is installed but was not loaded",
                env!("DPAIL_OPENBLAS_LIB")
            );
        } else if !cfg!(feature = "openblas") {
            assert!(!openblas());
        }
    }

    #[test]
    fn mismatched_inner_dimensions_are_refused() {
        let device = Device::flex();
        let r = std::panic::catch_unwind(|| {
            matmul_t(
                ramp([3, 4], 0, &device),
                ramp([5, 2], 0, &device),
                false,
                false,
            )
        });
        assert!(r.is_err());
    }
}
