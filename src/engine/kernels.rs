//! Hot loops on plain slices.
//!
//! Every sum is taken in one fixed order (16 running partial sums, reduced
//! pairwise, then the tail), whatever the CPU, so a result never depends on
//! the instruction set a build dispatches to at run time, nor on how a caller
//! batched its rows. `mul_add` is a correctly rounded fused multiply-add
//! everywhere; the wide-vector versions make it a single instruction.

use multiversion::multiversion;

const LANES: usize = 16;

fn reduce(mut acc: [f64; LANES]) -> f64 {
    let mut width = LANES / 2;
    while width > 0 {
        for l in 0..width {
            acc[l] += acc[l + width];
        }
        width /= 2;
    }
    acc[0]
}

/// `Σ a_i b_i` over the shorter length.
#[multiversion(targets("x86_64+avx512f+avx512vl+fma", "x86_64+avx2+fma"))]
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    dot_inline(a, b)
}

#[inline(always)]
fn dot_inline(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a_blocks, a_tail) = a[..n].as_chunks::<LANES>();
    let (b_blocks, b_tail) = b[..n].as_chunks::<LANES>();
    let mut acc = [0.0; LANES];
    for (x, y) in a_blocks.iter().zip(b_blocks) {
        for l in 0..LANES {
            acc[l] = x[l].mul_add(y[l], acc[l]);
        }
    }
    let mut tail = 0.0;
    for (x, y) in a_tail.iter().zip(b_tail) {
        tail = x.mul_add(*y, tail);
    }
    reduce(acc) + tail
}

/// Solves `S h = m` in place for the leading `k×k` block of the row-major
/// lower-triangular `s` (row stride `stride`), returning `|h|²`.
#[multiversion(targets("x86_64+avx512f+avx512vl+fma", "x86_64+avx2+fma"))]
pub fn forward_solve(s: &[f64], stride: usize, k: usize, h: &mut [f64]) -> f64 {
    let mut norm = 0.0;
    for j in 0..k {
        let row = &s[j * stride..j * stride + j + 1];
        h[j] = (h[j] - dot_inline(&row[..j], &h[..j])) / row[j];
        norm = h[j].mul_add(h[j], norm);
    }
    norm
}

/// Solves `S Z = U` in place for `k` contiguous rows of length `n` (`S` the
/// leading `k×k` block of the row-major lower-triangular `s`).
#[multiversion(targets("x86_64+avx512f+avx512vl+fma", "x86_64+avx2+fma"))]
pub fn forward_substitution_rows(s: &[f64], stride: usize, k: usize, rows: &mut [f64], n: usize) {
    for i in 0..k {
        let (solved, rest) = rows.split_at_mut(i * n);
        let target = &mut rest[..n];
        for (j, source) in solved.chunks_exact(n).enumerate() {
            let scale = -s[i * stride + j];
            for (t, v) in target.iter_mut().zip(source) {
                *t = scale.mul_add(*v, *t);
            }
        }
        let pivot = s[i * stride + i];
        target.iter_mut().for_each(|v| *v /= pivot);
    }
}

/// Copies the lower triangle of the `n×n` column-major `x` onto its upper
/// triangle, in 8×8 tiles to keep the strided writes in cache.
pub fn mirror_lower(x: &mut [f64], n: usize) {
    const T: usize = 8;
    for jb in (0..n).step_by(T) {
        for ib in (jb..n).step_by(T) {
            for j in jb..(jb + T).min(n) {
                for i in ib.max(j + 1)..(ib + T).min(n) {
                    x[i * n + j] = x[j * n + i];
                }
            }
        }
    }
}

/// Output columns and rows of one register tile of [`matvec_rows`].
const TILE_COLUMNS: usize = 32;
const TILE_ROWS: usize = 4;

/// `outs[r] = X · rows[r]` for each row-major row, `X` a full `n×n`
/// column-major matrix.
///
/// Every output entry is one chain of fused multiply-adds over the columns
/// of `X` in order, starting from zero, whichever loop computes it, so a
/// row's result is the same however many rows share the call. A few rows
/// stream whole columns (four at a time); more rows work in register tiles
/// of 4 rows × 32 outputs over a packed strip of `X`.
#[multiversion(targets("x86_64+avx512f+avx512vl+fma", "x86_64+avx2+fma"))]
pub fn matvec_rows(x: &[f64], n: usize, rows: &[f64], outs: &mut [f64]) {
    let count = rows.len() / n;
    if count < TILE_ROWS {
        for (row, out) in rows.chunks_exact(n).zip(outs.chunks_exact_mut(n)) {
            matvec_streaming(x, n, row, out);
        }
        return;
    }
    let mut strip = vec![0.0; n * TILE_COLUMNS];
    for c in (0..n).step_by(TILE_COLUMNS) {
        let width = TILE_COLUMNS.min(n - c);
        for k in 0..n {
            strip[k * TILE_COLUMNS..k * TILE_COLUMNS + width]
                .copy_from_slice(&x[k * n + c..k * n + c + width]);
        }
        let mut r0 = 0;
        while r0 + TILE_ROWS <= count {
            let tile_rows = &rows[r0 * n..(r0 + TILE_ROWS) * n];
            let mut acc = [[0.0f64; TILE_COLUMNS]; TILE_ROWS];
            tile(&strip, n, tile_rows, &mut acc);
            for (r, acc) in acc.iter().enumerate() {
                outs[(r0 + r) * n + c..(r0 + r) * n + c + width].copy_from_slice(&acc[..width]);
            }
            r0 += TILE_ROWS;
        }
        for r in r0..count {
            let mut acc = [0.0f64; TILE_COLUMNS];
            for k in 0..n {
                let scale = rows[r * n + k];
                let line = &strip[k * TILE_COLUMNS..(k + 1) * TILE_COLUMNS];
                for j in 0..TILE_COLUMNS {
                    acc[j] = scale.mul_add(line[j], acc[j]);
                }
            }
            outs[r * n + c..r * n + c + width].copy_from_slice(&acc[..width]);
        }
    }
}

/// One register tile: `acc[r][j] = Σ_k rows[r][k] · strip[k][j]`, each sum a
/// fused multiply-add chain over `k` in order.
#[inline(always)]
fn tile(strip: &[f64], n: usize, rows: &[f64], acc: &mut [[f64; TILE_COLUMNS]; TILE_ROWS]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: avx512f is available, and `tile_avx512` checks the lengths.
        unsafe { avx512::tile(strip, n, rows, acc) };
        return;
    }
    for k in 0..n {
        let line = &strip[k * TILE_COLUMNS..(k + 1) * TILE_COLUMNS];
        for (r, acc) in acc.iter_mut().enumerate() {
            let scale = rows[r * n + k];
            for j in 0..TILE_COLUMNS {
                acc[j] = scale.mul_add(line[j], acc[j]);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::{
        __m512d, _mm512_fmadd_pd, _mm512_loadu_pd, _mm512_set1_pd, _mm512_setzero_pd,
        _mm512_storeu_pd,
    };

    use super::{TILE_COLUMNS, TILE_ROWS};

    /// [`super::tile`] with the 16 sums held in AVX-512 registers; the same
    /// fused multiply-adds in the same order as the portable loop.
    #[target_feature(enable = "avx512f")]
    pub(super) fn tile(
        strip: &[f64],
        n: usize,
        rows: &[f64],
        acc: &mut [[f64; TILE_COLUMNS]; TILE_ROWS],
    ) {
        assert!(strip.len() >= n * TILE_COLUMNS && rows.len() >= n * TILE_ROWS);
        let mut sums = [[_mm512_setzero_pd(); 4]; TILE_ROWS];
        for k in 0..n {
            let base = strip[k * TILE_COLUMNS..].as_ptr();
            // SAFETY: `strip` holds at least (k + 1) · 32 values (asserted).
            let line: [__m512d; 4] =
                std::array::from_fn(|q| unsafe { _mm512_loadu_pd(base.add(8 * q)) });
            for (r, sums) in sums.iter_mut().enumerate() {
                let scale = _mm512_set1_pd(rows[r * n + k]);
                for q in 0..4 {
                    sums[q] = _mm512_fmadd_pd(scale, line[q], sums[q]);
                }
            }
        }
        for (sums, acc) in sums.iter().zip(acc.iter_mut()) {
            for q in 0..4 {
                // SAFETY: each `acc` row holds 32 values.
                unsafe { _mm512_storeu_pd(acc[8 * q..].as_mut_ptr(), sums[q]) };
            }
        }
    }
}

/// `out = X · v`, streaming the columns of `X` eight at a time.
#[inline(always)]
fn matvec_streaming(x: &[f64], n: usize, v: &[f64], out: &mut [f64]) {
    const GROUP: usize = 8;
    out.fill(0.0);
    let mut k = 0;
    while k + GROUP <= n {
        let columns: [&[f64]; GROUP] = std::array::from_fn(|q| &x[(k + q) * n..(k + q + 1) * n]);
        let scales: [f64; GROUP] = std::array::from_fn(|q| v[k + q]);
        for (i, o) in out.iter_mut().enumerate() {
            let mut acc = *o;
            for q in 0..GROUP {
                acc = scales[q].mul_add(columns[q][i], acc);
            }
            *o = acc;
        }
        k += GROUP;
    }
    for k in k..n {
        for (o, a) in out.iter_mut().zip(&x[k * n..(k + 1) * n]) {
            *o = v[k].mul_add(*a, *o);
        }
    }
}

/// `outs[r][..base + r] = Σ_i rows[r][i] · t[i·stride..i·stride + base + r]`
/// for each row `r` of the row-major `rows` (length `n` each): the products
/// of a row-major matrix's transpose with each row, over a width that grows
/// by one per row. Summed over `i` in order, so a row's result does not
/// depend on the others; each row of `t` is applied to every row in turn.
#[multiversion(targets("x86_64+avx512f+avx512vl+fma", "x86_64+avx2+fma"))]
pub fn transposed_matvec_rows(
    t: &[f64],
    stride: usize,
    base: usize,
    rows: &[f64],
    n: usize,
    outs: &mut [f64],
) {
    outs.fill(0.0);
    for i in 0..n {
        let line = &t[i * stride..(i + 1) * stride];
        for (r, (row, out)) in rows
            .chunks_exact(n)
            .zip(outs.chunks_exact_mut(stride))
            .enumerate()
        {
            let scale = row[i];
            let width = base + r;
            for (o, v) in out[..width].iter_mut().zip(&line[..width]) {
                *o = v.mul_add(scale, *o);
            }
        }
    }
}

/// A read-only matrix view: entry `(i, j)` is
/// `values[i · row_stride + j · column_stride]`.
#[derive(Clone, Copy)]
pub struct Strided<'a> {
    pub values: &'a [f64],
    pub rows: usize,
    pub columns: usize,
    pub row_stride: usize,
    pub column_stride: usize,
}

/// Column panel width of [`lower_rank_update`].
const PANEL: usize = 64;

/// `target += scale · V Vᵀ` on the lower triangle of the square column-major
/// `target` (entries above the diagonal inside each 64-wide panel's diagonal
/// block are touched too), one matrix product per column panel.
pub fn lower_rank_update(target: &mut nalgebra::DMatrix<f64>, scale: f64, v: Strided<'_>) {
    let n = target.nrows();
    let last = (v.rows.max(1) - 1) * v.row_stride + (v.columns.max(1) - 1) * v.column_stride;
    assert!(target.ncols() == n && v.rows == n && (v.columns == 0 || last < v.values.len()));
    if v.columns == 0 {
        return;
    }
    let c = target.as_mut_slice();
    for start in (0..n).step_by(PANEL) {
        let width = PANEL.min(n - start);
        // SAFETY: every index the product touches is inside the slices: rows
        // start..n of V (bounded by `last`, asserted) and the block
        // (start..n) × (start..start + width) of the n×n target.
        unsafe {
            matrixmultiply::dgemm(
                n - start,
                v.columns,
                width,
                scale,
                v.values.as_ptr().add(start * v.row_stride),
                v.row_stride as isize,
                v.column_stride as isize,
                v.values.as_ptr().add(start * v.row_stride),
                v.column_stride as isize,
                v.row_stride as isize,
                1.0,
                c.as_mut_ptr().add(start * n + start),
                1,
                n as isize,
            );
        }
    }
}

/// `out += scale · x`.
#[multiversion(targets("x86_64+avx512f+avx512vl+fma", "x86_64+avx2+fma"))]
pub fn axpy(scale: f64, x: &[f64], out: &mut [f64]) {
    for (o, x) in out.iter_mut().zip(x) {
        *o = x.mul_add(scale, *o);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dot_handles_every_tail_length() {
        for n in 0..40 {
            let a: Vec<f64> = (0..n).map(|i| i as f64 + 1.0).collect();
            let want: f64 = a.iter().map(|v| v * v).sum();
            assert_eq!(dot(&a, &a), want, "n = {n}");
        }
    }

    #[test]
    fn matvec_rows_is_the_same_for_one_row_or_many() {
        for n in [23, 70] {
            matvec_rows_case(n);
        }
    }

    fn matvec_rows_case(n: usize) {
        let x: Vec<f64> = (0..n * n)
            .map(|i| ((i * 37) % 101) as f64 / 101.0 - 0.4)
            .collect();
        let rows: Vec<f64> = (0..9 * n).map(|i| ((i * 13) % 17) as f64 / 17.0).collect();
        let mut together = vec![0.0; 9 * n];
        matvec_rows(&x, n, &rows, &mut together);
        for r in 0..9 {
            let mut alone = vec![0.0; n];
            matvec_rows(&x, n, &rows[r * n..(r + 1) * n], &mut alone);
            assert_eq!(alone, together[r * n..(r + 1) * n]);
            for (i, got) in alone.iter().enumerate() {
                let want: f64 = (0..n).map(|j| x[j * n + i] * rows[r * n + j]).sum();
                assert!((got - want).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn transposed_matvec_rows_grows_by_one_per_row() {
        let (stride, n, base) = (8, 4, 2);
        let t: Vec<f64> = (0..n * stride).map(|i| i as f64).collect();
        let rows = [1.0, -2.0, 0.5, 3.0, 0.0, 1.0, 1.0, -1.0];
        let mut outs = vec![9.0; 2 * stride];
        transposed_matvec_rows(&t, stride, base, &rows, n, &mut outs);
        for r in 0..2 {
            for j in 0..stride {
                let want: f64 = if j < base + r {
                    (0..n).map(|i| rows[r * n + i] * t[i * stride + j]).sum()
                } else {
                    0.0
                };
                assert_eq!(outs[r * stride + j], want, "row {r} column {j}");
            }
        }
    }
}
