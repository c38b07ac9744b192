//! Matrix products with bfloat16 inputs and fp32 accumulation, for x86 CPUs with AVX-512 BF16
//! (`vdpbf16ps`: 32 multiply-adds per instruction where an fp32 FMA does 16; AMD Zen 4 and
//! later, Intel Cooper Lake and Sapphire Rapids). Both operands are rounded to bf16 (nearest
//! even, as the instruction rounds) while they are packed; every product and sum is fp32.
//!
//! Opt-in per thread ([`with_precision`], what `dpail.precision = "bf16"` sets around each
//! share of an update): while it holds, the custom product op of [`super::blas`] runs here for
//! every product large enough to pack. The CPU is asked once at run time; without the
//! instructions, or with `DPAIL_BF16=off`, `with_precision` leaves the fp32 kernels in place,
//! so a config that asks for bf16 runs everywhere and gives the fp32 figures where the CPU
//! cannot round.
//!
//! The kernel: op(b) is packed once per block of `KC` pairs of its rows into panels of `NR`
//! columns, each entry a u32 holding the bf16 pair (row 2q, row 2q+1) of a column; op(a) into
//! panels of `MR` rows. One micro-tile (`MR` × `NR` of c, 28 zmm accumulators)
//! then costs per pair two loads of b, `MR` broadcasts of a and 2·`MR` `vdpbf16ps`.

use std::cell::Cell;

use serde::{Deserialize, Serialize};

/// The precision of an update's matrix products (`dpail.precision`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// fp32 operands and sums (OpenBLAS or the `gemm` crate).
    #[default]
    Fp32,
    /// Operands rounded to bfloat16, products summed in fp32, where the CPU has AVX-512 BF16
    /// (elsewhere fp32).
    Bf16,
}

thread_local! {
    static ACTIVE: Cell<bool> = const { Cell::new(false) };
}

/// Whether this CPU has AVX-512 BF16 and `DPAIL_BF16` does not turn it off (asked once).
pub fn available() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVAILABLE.get_or_init(|| std::env::var("DPAIL_BF16").as_deref() != Ok("off") && cpu_has_bf16())
}

#[cfg(target_arch = "x86_64")]
fn cpu_has_bf16() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bf16")
}

#[cfg(not(target_arch = "x86_64"))]
fn cpu_has_bf16() -> bool {
    false
}

/// Whether bf16 products are in effect on this thread for `precision` on a CPU that does
/// (`available`) or does not have the instructions: only bf16 asked for where they exist.
pub fn effective(precision: Precision, available: bool) -> bool {
    precision == Precision::Bf16 && available
}

/// Runs `f` with this thread's products at `precision` (bf16 only where [`available`]), and
/// restores the previous setting afterwards, also when `f` panics.
pub fn with_precision<T>(precision: Precision, f: impl FnOnce() -> T) -> T {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            ACTIVE.set(self.0);
        }
    }
    let _restore = Restore(ACTIVE.replace(effective(precision, available())));
    f()
}

/// Whether this thread's products run in bf16 now.
pub fn active() -> bool {
    ACTIVE.get()
}

/// Rows of c per micro-tile: 2·MR accumulators + 2 of b + 1 broadcast fit the 32 zmm registers.
const MR: usize = 14;
/// Columns of c per micro-tile: two zmm of 16 fp32.
pub const NR: usize = 32;
/// Pairs of the inner dimension per block: a block of packed b for 256 columns is 256 KiB,
/// which stays in L2 while every row panel passes over it.
const KC: usize = 256;

/// a's value, rounded to bf16 (nearest even; subnormals flushed to zero and NaN kept quiet,
/// as `vcvtne2ps2bf16` does), in the low 16 bits.
pub fn to_bf16(x: f32) -> u32 {
    let u = x.to_bits();
    if u & 0x7f80_0000 == 0 {
        return (u >> 16) & 0x8000;
    }
    if u & 0x7fff_ffff > 0x7f80_0000 {
        return (u >> 16) | 0x40;
    }
    (u + 0x7fff + ((u >> 16) & 1)) >> 16
}

/// A bf16 (low 16 bits) as f32.
pub fn from_bf16(h: u32) -> f32 {
    f32::from_bits(h << 16)
}

/// Element (i, j) of op(x) for a row-major x whose op is rows × cols: the packing's edges and
/// the tests' reference product read the operands through it.
#[inline(always)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn at(x: &[f32], trans: bool, rows: usize, cols: usize, i: usize, j: usize) -> f32 {
    if trans {
        x[j * rows + i]
    } else {
        x[i * cols + j]
    }
}

/// The bf16 pair (lo, hi) in one u32, as `vdpbf16ps` reads it.
fn pair(lo: f32, hi: f32) -> u32 {
    to_bf16(lo) | (to_bf16(hi) << 16)
}

/// c ← op(a)·op(b) on row-major slices (c overwritten), op transposing where the flag is set;
/// `mkn` = (m, k, n) of op(a) (m × k) · op(b) (k × n). Both operands rounded to bf16, sums in
/// fp32. Panics where the slices are shorter than the shape needs, or where the CPU lacks the
/// instructions ([`available`]: callers check it, through [`active`]).
pub fn gemm(a: &[f32], trans_a: bool, b: &[f32], trans_b: bool, c: &mut [f32], mkn: [usize; 3]) {
    let [m, k, n] = mkn;
    assert!(
        a.len() >= m * k && b.len() >= k * n && c.len() >= m * n,
        "bf16 gemm: slices shorter than (m, k, n) = {mkn:?} needs"
    );
    assert!(cpu_has_bf16(), "bf16 gemm: this CPU has no AVX-512 BF16");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        c[..m * n].fill(0.0);
        return;
    }
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the CPU has avx512f and avx512bf16 (asserted above); the slice lengths were
    // checked against the shape, which is all the kernel's indexing relies on.
    unsafe {
        x86::gemm(a, trans_a, b, trans_b, c, mkn)
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{KC, MR, NR, at, pair};
    use std::arch::x86_64::*;

    /// Sixteen u32 pairs (lo[i], hi[i]) of 16 floats each, rounded to bf16.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn interleave(lo: *const f32, hi: *const f32) -> __m512i {
        // SAFETY (caller): 16 floats readable at each pointer.
        unsafe {
            let l = _mm512_cvtepu16_epi32(std::mem::transmute::<__m256bh, __m256i>(
                _mm512_cvtneps_pbh(_mm512_loadu_ps(lo)),
            ));
            let h = _mm512_cvtepu16_epi32(std::mem::transmute::<__m256bh, __m256i>(
                _mm512_cvtneps_pbh(_mm512_loadu_ps(hi)),
            ));
            _mm512_or_si512(l, _mm512_slli_epi32::<16>(h))
        }
    }

    /// Sixteen u32 pairs of 32 consecutive floats: (x[0], x[1]), (x[2], x[3]), …
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn consecutive(x: *const f32) -> __m512i {
        // SAFETY (caller): 32 floats readable at x.
        unsafe {
            std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(
                _mm512_loadu_ps(x.add(16)),
                _mm512_loadu_ps(x),
            ))
        }
    }

    /// Pairs `q0..q1` of the k × n matrix op(b), as panels of NR columns: entry
    /// ((p·(q1 − q0) + q − q0)·NR + jj) holds rows (2q, 2q + 1) of column p·NR + jj, zero
    /// beyond k or n.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn pack_b(
        b: &[f32],
        trans: bool,
        [k, n]: [usize; 2],
        q0: usize,
        q1: usize,
        out: &mut [u32],
    ) {
        let qs = q1 - q0;
        let panels = n.div_ceil(NR);
        debug_assert!(out.len() >= panels * qs * NR);
        // Transposed (b is n × k: column j of op(b) is row j of b, its pairs consecutive):
        // sixteen pairs of sixteen columns at a time, converted as rows and written transposed
        // through a small block; what is left (k's and n's edges) goes pair by pair below.
        let mut done = q0;
        if trans {
            let mut block = [[0u32; 16]; 16];
            while done + 16 <= q1 && 2 * done + 32 <= k {
                for p in 0..panels {
                    for half in 0..2 {
                        let j0 = p * NR + half * 16;
                        if j0 + 16 > n {
                            continue;
                        }
                        for (jj, row) in block.iter_mut().enumerate() {
                            // SAFETY: row j0 + jj of b (n × k) holds floats 2·done..2·done + 32.
                            unsafe {
                                let v = consecutive(b.as_ptr().add((j0 + jj) * k + 2 * done));
                                _mm512_storeu_si512(row.as_mut_ptr().cast(), v);
                            }
                        }
                        for t in 0..16 {
                            let d = &mut out[(p * qs + done + t - q0) * NR + half * 16..][..16];
                            for (jj, e) in d.iter_mut().enumerate() {
                                *e = block[jj][t];
                            }
                        }
                    }
                }
                // Columns past the last full half-panel, for these sixteen pairs.
                for q in done..done + 16 {
                    for j in (n / 16) * 16..n.div_ceil(NR) * NR {
                        let e = &mut out[((j / NR) * qs + q - q0) * NR + j % NR];
                        *e = if j >= n {
                            0
                        } else {
                            pair(b[j * k + 2 * q], b[j * k + 2 * q + 1])
                        };
                    }
                }
                done += 16;
            }
        }
        for p in 0..panels {
            for q in done..q1 {
                let dst = &mut out[(p * qs + q - q0) * NR..][..NR];
                let (r0, r1) = (2 * q, 2 * q + 1);
                for half in 0..2 {
                    let j0 = p * NR + half * 16;
                    let d = &mut dst[half * 16..half * 16 + 16];
                    if !trans && r1 < k && j0 + 16 <= n {
                        // SAFETY: rows r0 and r1 of b (k × n) hold columns j0..j0 + 16.
                        unsafe {
                            let v = interleave(
                                b.as_ptr().add(r0 * n + j0),
                                b.as_ptr().add(r1 * n + j0),
                            );
                            _mm512_storeu_si512(d.as_mut_ptr().cast(), v);
                        }
                        continue;
                    }
                    for (jj, e) in d.iter_mut().enumerate() {
                        let j = j0 + jj;
                        *e = if j >= n {
                            0
                        } else {
                            let lo = at(b, trans, k, n, r0, j);
                            let hi = if r1 < k {
                                at(b, trans, k, n, r1, j)
                            } else {
                                0.0
                            };
                            pair(lo, hi)
                        };
                    }
                }
            }
        }
    }

    /// Pairs `q0..q1` of rows `i0..i0 + MR` of the m × k matrix a (untransposed: its rows hold
    /// the pairs), zero beyond m or k, row-major with a fixed row stride of KC pairs: entry
    /// (r·KC + q − q0).
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn pack_a_rows(
        a: &[f32],
        [m, k]: [usize; 2],
        i0: usize,
        q0: usize,
        q1: usize,
        out: &mut [u32],
    ) {
        let qs = q1 - q0;
        let rows = MR.min(m - i0);
        debug_assert!(out.len() >= MR * KC);
        for r in 0..MR {
            let dst = &mut out[r * KC..r * KC + qs];
            if r >= rows {
                dst.fill(0);
                continue;
            }
            let row = &a[(i0 + r) * k..(i0 + r + 1) * k];
            let mut q = q0;
            // Sixteen pairs (32 floats) at a time, then the rest one pair at a time.
            while q + 16 <= q1 && 2 * q + 32 <= k {
                // SAFETY: the row holds floats 2q..2q + 32 and dst pairs q − q0..+16.
                unsafe {
                    let v = consecutive(row.as_ptr().add(2 * q));
                    _mm512_storeu_si512(dst.as_mut_ptr().add(q - q0).cast(), v);
                }
                q += 16;
            }
            for q in q..q1 {
                let hi = if 2 * q + 1 < k { row[2 * q + 1] } else { 0.0 };
                dst[q - q0] = pair(row[2 * q], hi);
            }
        }
    }

    /// Pairs `q0..q1` of every row of op(a) = aᵀ, a being k × m (rows 2q and 2q + 1 of a hold
    /// one pair of every row of op(a)), pair-major over all rows: entry ((q − q0)·stride + i),
    /// zero for i ≥ m up to `stride`. One pass over a's rows in order; packing each row panel
    /// on its own read every row of a once per panel, a cache line for 14 floats.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn pack_a_columns(
        a: &[f32],
        [m, k]: [usize; 2],
        q0: usize,
        q1: usize,
        stride: usize,
        out: &mut [u32],
    ) {
        debug_assert!(stride >= m && out.len() >= (q1 - q0) * stride);
        for q in q0..q1 {
            let dst = &mut out[(q - q0) * stride..][..stride];
            let (r0, r1) = (2 * q, 2 * q + 1);
            let mut i = 0;
            if r1 < k {
                while i + 16 <= m {
                    // SAFETY: rows r0 and r1 of a (k × m) hold columns i..i + 16.
                    unsafe {
                        let v = interleave(a.as_ptr().add(r0 * m + i), a.as_ptr().add(r1 * m + i));
                        _mm512_storeu_si512(dst.as_mut_ptr().add(i).cast(), v);
                    }
                    i += 16;
                }
            }
            for (i, e) in dst.iter_mut().enumerate().skip(i) {
                *e = if i >= m {
                    0
                } else {
                    let hi = if r1 < k { a[r1 * m + i] } else { 0.0 };
                    pair(a[r0 * m + i], hi)
                };
            }
        }
    }

    /// c (rows × cols at c, row stride ldc) ← (accumulate: c +) the product of a panel of MR
    /// rows (pair-major with `a_stride` entries per pair, as [`pack_a_columns`] lays it out, or
    /// row-major with row stride KC, as [`pack_a_rows`]) and a panel of NR columns over `qs`
    /// pairs. Both layouts put every broadcast at a constant offset from one pointer that moves
    /// by a fixed step per pair.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const PAIR_MAJOR: bool>(
        qs: usize,
        a: *const u32,
        a_stride: usize,
        b: *const u32,
        c: *mut f32,
        ldc: usize,
        rows: usize,
        cols: usize,
        accumulate: bool,
    ) {
        let m0: __mmask16 = if cols >= 16 {
            0xffff
        } else {
            ((1u32 << cols) - 1) as u16
        };
        let m1: __mmask16 = if cols >= NR {
            0xffff
        } else if cols > 16 {
            ((1u32 << (cols - 16)) - 1) as u16
        } else {
            0
        };
        // SAFETY (caller): a holds qs·MR pairs, b qs·NR, and c's rows × cols tile is writable
        // (the masks keep every store inside it).
        unsafe {
            let mut acc0 = [_mm512_setzero_ps(); MR];
            let mut acc1 = [_mm512_setzero_ps(); MR];
            if accumulate {
                for r in 0..rows {
                    acc0[r] = _mm512_maskz_loadu_ps(m0, c.add(r * ldc));
                    acc1[r] = _mm512_maskz_loadu_ps(m1, c.add(r * ldc + 16));
                }
            }
            for q in 0..qs {
                let b0 = std::mem::transmute::<__m512i, __m512bh>(_mm512_loadu_si512(
                    b.add(q * NR).cast(),
                ));
                let b1 = std::mem::transmute::<__m512i, __m512bh>(_mm512_loadu_si512(
                    b.add(q * NR + 16).cast(),
                ));
                let aq = if PAIR_MAJOR {
                    a.add(q * a_stride)
                } else {
                    a.add(q)
                };
                for r in 0..MR {
                    let at = if PAIR_MAJOR {
                        aq.add(r)
                    } else {
                        aq.add(r * KC)
                    };
                    let x = std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(*at as i32));
                    acc0[r] = _mm512_dpbf16_ps(acc0[r], x, b0);
                    acc1[r] = _mm512_dpbf16_ps(acc1[r], x, b1);
                }
            }
            for r in 0..rows {
                _mm512_mask_storeu_ps(c.add(r * ldc), m0, acc0[r]);
                _mm512_mask_storeu_ps(c.add(r * ldc + 16), m1, acc1[r]);
            }
        }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub(super) unsafe fn gemm(
        a: &[f32],
        trans_a: bool,
        b: &[f32],
        trans_b: bool,
        c: &mut [f32],
        mkn: [usize; 3],
    ) {
        let [_, k, n] = mkn;
        let pairs = k.div_ceil(2);
        let panels = n.div_ceil(NR);
        // The packed blocks live in per-thread buffers that only grow: a fresh allocation of
        // b's block (256 KiB for 256 columns) per product would be mapped and zeroed each time.
        // op(a) transposed is packed a whole block at a time (every row, pair-major), else one
        // row panel at a time.
        let a_len = if trans_a {
            KC.min(pairs) * a_stride(mkn[0])
        } else {
            KC * MR
        };
        SCRATCH.with_borrow_mut(|(ap, bp)| {
            grow(bp, panels * KC.min(pairs) * NR);
            grow(ap, a_len);
            // SAFETY: as this function's (the caller's) contract; the buffers are long enough.
            unsafe { blocks(a, trans_a, b, trans_b, c, mkn, ap, bp) }
        })
    }

    /// Entries per pair of a transposed op(a) packed whole: every tile's MR rows, and every
    /// sixteen-row store, stay inside it.
    fn a_stride(m: usize) -> usize {
        (m.div_ceil(MR) * MR).max(m.div_ceil(16) * 16)
    }

    thread_local! {
        static SCRATCH: std::cell::RefCell<(Vec<u32>, Vec<u32>)> =
            const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
    }

    fn grow(v: &mut Vec<u32>, len: usize) {
        if v.len() < len {
            v.resize(len, 0);
        }
    }

    /// The blocked product into c, with ap and bp long enough for one block of each operand
    /// (every entry a block's tiles read is written by its packing first).
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn blocks(
        a: &[f32],
        trans_a: bool,
        b: &[f32],
        trans_b: bool,
        c: &mut [f32],
        mkn: [usize; 3],
        ap: &mut [u32],
        bp: &mut [u32],
    ) {
        let [m, k, n] = mkn;
        let pairs = k.div_ceil(2);
        let panels = n.div_ceil(NR);
        let mut q0 = 0;
        while q0 < pairs {
            let q1 = (q0 + KC).min(pairs);
            let qs = q1 - q0;
            // SAFETY: bp and ap hold a block's panels; the tile's indices stay inside c's m × n
            // (rows and cols are clipped to it) and inside the packed blocks.
            unsafe {
                pack_b(b, trans_b, [k, n], q0, q1, bp);
                let stride = a_stride(m);
                if trans_a {
                    pack_a_columns(a, [m, k], q0, q1, stride, ap);
                }
                for i0 in (0..m).step_by(MR) {
                    if !trans_a {
                        pack_a_rows(a, [m, k], i0, q0, q1, ap);
                    }
                    let rows = MR.min(m - i0);
                    for p in 0..panels {
                        let cols = NR.min(n - p * NR);
                        let (b, c) = (
                            bp.as_ptr().add(p * qs * NR),
                            c.as_mut_ptr().add(i0 * n + p * NR),
                        );
                        if trans_a {
                            let a = ap.as_ptr().add(i0);
                            tile::<true>(qs, a, stride, b, c, n, rows, cols, q0 > 0);
                        } else {
                            tile::<false>(qs, ap.as_ptr(), KC, b, c, n, rows, cols, q0 > 0);
                        }
                    }
                }
            }
            q0 = q1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(len: usize, seed: usize) -> Vec<f32> {
        (0..len)
            .map(|i| (((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.5 - 1.0) * 1.7)
            .collect()
    }

    /// The product of the bf16-rounded operands, summed in f64: what the kernel must give up
    /// to fp32 summation.
    fn reference(a: &[f32], ta: bool, b: &[f32], tb: bool, [m, k, n]: [usize; 3]) -> Vec<f32> {
        let r = |x: f32| from_bf16(to_bf16(x)) as f64;
        let mut c = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let s: f64 = (0..k)
                    .map(|l| r(at(a, ta, m, k, i, l)) * r(at(b, tb, k, n, l, j)))
                    .sum();
                c[i * n + j] = s as f32;
            }
        }
        c
    }

    fn skip() -> bool {
        if !cpu_has_bf16() {
            eprintln!("skipped: this CPU has no AVX-512 BF16 (the test checks nothing here)");
            return true;
        }
        false
    }

    #[test]
    fn rounding_is_nearest_even_and_flushes_subnormals() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        // 1 + 2⁻⁸ is halfway between 1 and 1 + 2⁻⁷: ties go to the even neighbour (1).
        assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
        // 1 + 3·2⁻⁸ is halfway between 1 + 2⁻⁷ and 1 + 2⁻⁶: to the even one, 1 + 2⁻⁶.
        assert_eq!(from_bf16(to_bf16(1.0 + 3.0 / 256.0)), 1.0 + 1.0 / 64.0);
        assert_eq!(from_bf16(to_bf16(-2.5)), -2.5);
        assert_eq!(to_bf16(f32::MIN_POSITIVE / 4.0), 0);
        assert_eq!(to_bf16(-f32::MIN_POSITIVE / 4.0), 0x8000);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
        // The largest finite values round up to infinity, as the instruction does.
        assert_eq!(from_bf16(to_bf16(f32::MAX)), f32::INFINITY);
    }

    #[test]
    fn scalar_rounding_matches_the_instruction() {
        if skip() {
            return;
        }
        // Values across magnitudes, ties, subnormals, infinities: packed by the vector path
        // (32 consecutive floats of an untransposed a) and by the scalar one (a's tail).
        // Random mantissas and signs over exponents 2⁻²⁷..2³² (no product can overflow),
        // with ties, subnormals and signed zeros among them.
        let mut xs: Vec<f32> = (0..4096u32)
            .map(|i| {
                let h = i.wrapping_mul(2_654_435_761);
                f32::from_bits((h & 0x807f_ffff) | ((100 + (h >> 8) % 60) << 23))
            })
            .collect();
        xs[..6].copy_from_slice(&[
            1.0 + 1.0 / 256.0,
            1.0 + 3.0 / 256.0,
            1e-40,
            -1e-40,
            -0.0,
            0.0,
        ]);
        // a = xs as 128 × 32 times the identity reads back each rounded value.
        let (m, k) = (128, 32);
        let mut c = vec![0f32; m * k];
        let mut eye = vec![0f32; k * k];
        for i in 0..k {
            eye[i * k + i] = 1.0;
        }
        gemm(&xs, false, &eye, false, &mut c, [m, k, k]);
        for (i, (&x, &y)) in xs.iter().zip(&c).enumerate() {
            let want = from_bf16(to_bf16(x));
            assert!(
                want.to_bits() == y.to_bits() || (want == 0.0 && y == 0.0),
                "entry {i}: {x:e} rounded to {y:e}, the scalar rule gives {want:e}"
            );
        }
    }

    #[test]
    fn every_transpose_combination_and_edge_matches_the_rounded_product() {
        if skip() {
            return;
        }
        // Odd k (a padded pair), rows and columns off the 14 × 32 tile, more than one
        // block of pairs (k > 2·256), a single row and column.
        for mkn in [
            [37, 45, 50],
            [14, 2, 32],
            [1, 1, 1],
            [30, 600, 70],
            [64, 1031, 17],
            [16, 3, 33],
        ] {
            let [m, k, n] = mkn;
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let a = ramp(m * k, 1);
                let b = ramp(k * n, 2);
                let mut c = vec![f32::NAN; m * n];
                gemm(&a, ta, &b, tb, &mut c, mkn);
                let want = reference(&a, ta, &b, tb, mkn);
                let scale = (k as f32).sqrt() * 3.0;
                for (i, (&x, &y)) in c.iter().zip(&want).enumerate() {
                    assert!(
                        (x - y).abs() <= 2e-6 * scale * (1.0 + y.abs()),
                        "{mkn:?} ta={ta} tb={tb} entry {i}: {x} against {y}"
                    );
                }
            }
        }
    }

    #[test]
    fn close_to_the_fp32_product() {
        if skip() {
            return;
        }
        let mkn = [96, 640, 64];
        let [m, k, n] = mkn;
        let a = ramp(m * k, 3);
        let b = ramp(k * n, 4);
        let mut c = vec![0f32; m * n];
        gemm(&a, false, &b, false, &mut c, mkn);
        let mut exact = vec![0f32; m * n];
        crate::ops::blas::sgemm(&a, false, &b, false, &mut exact, mkn, 0.0);
        let norm = |v: &[f32]| v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
        let diff: Vec<f32> = c.iter().zip(&exact).map(|(x, y)| x - y).collect();
        let rel = norm(&diff) / norm(&exact);
        // bf16 keeps 8 bits of mantissa: each operand's rounding error is at most 2⁻⁹, and
        // independent errors add up to about that over the whole product.
        assert!(rel < 4e-3 && rel > 1e-5, "relative error {rel}");
    }

    #[test]
    fn the_setting_is_per_thread_restored_and_falls_back() {
        assert!(!effective(Precision::Bf16, false), "no instructions: fp32");
        assert!(!effective(Precision::Fp32, true));
        assert!(effective(Precision::Bf16, true));
        assert!(!active());
        let inner = with_precision(Precision::Bf16, || {
            let other = std::thread::spawn(active).join().unwrap();
            assert!(!other, "another thread keeps fp32");
            let nested = with_precision(Precision::Fp32, active);
            assert!(!nested);
            active()
        });
        assert_eq!(inner, available());
        assert!(!active(), "restored");
        let _ = std::panic::catch_unwind(|| with_precision(Precision::Bf16, || panic!("inside")));
        assert!(!active(), "restored after a panic");
        let parsed: Precision = serde_json::from_str("\"bf16\"").unwrap();
        assert_eq!(parsed, Precision::Bf16);
        assert!(serde_json::from_str::<Precision>("\"fp16\"").is_err());
    }
}
