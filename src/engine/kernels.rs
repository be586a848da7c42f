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

/// `outs[r] = X · rows[r]` for each row-major row, `X` a full `n×n`
/// column-major matrix.
///
/// Each output entry is summed over the columns in order, so the result for
/// a row is the same however many rows share the call. Columns are taken
/// four at a time and each quad is applied to every row while it is in cache.
#[multiversion(targets("x86_64+avx512f+avx512vl+fma", "x86_64+avx2+fma"))]
pub fn matvec_rows(x: &[f64], n: usize, rows: &[f64], outs: &mut [f64]) {
    outs.fill(0.0);
    let mut j = 0;
    while j + 4 <= n {
        let c = [
            &x[j * n..(j + 1) * n],
            &x[(j + 1) * n..(j + 2) * n],
            &x[(j + 2) * n..(j + 3) * n],
            &x[(j + 3) * n..(j + 4) * n],
        ];
        for (row, out) in rows.chunks_exact(n).zip(outs.chunks_exact_mut(n)) {
            let s = [row[j], row[j + 1], row[j + 2], row[j + 3]];
            for i in 0..n {
                let mut o = out[i];
                o = c[0][i].mul_add(s[0], o);
                o = c[1][i].mul_add(s[1], o);
                o = c[2][i].mul_add(s[2], o);
                o = c[3][i].mul_add(s[3], o);
                out[i] = o;
            }
        }
        j += 4;
    }
    for j in j..n {
        let c = &x[j * n..(j + 1) * n];
        for (row, out) in rows.chunks_exact(n).zip(outs.chunks_exact_mut(n)) {
            for i in 0..n {
                out[i] = c[i].mul_add(row[j], out[i]);
            }
        }
    }
}

/// `out[..width] = Σ_i v_i · t[i·stride..i·stride + width]`, summed over `i`
/// in order: the product of a row-major matrix's transpose with `v`.
#[multiversion(targets("x86_64+avx512f+avx512vl+fma", "x86_64+avx2+fma"))]
pub fn transposed_matvec(t: &[f64], stride: usize, width: usize, v: &[f64], out: &mut [f64]) {
    let out = &mut out[..width];
    out.fill(0.0);
    for (i, &scale) in v.iter().enumerate() {
        let row = &t[i * stride..i * stride + width];
        for (o, r) in out.iter_mut().zip(row) {
            *o = r.mul_add(scale, *o);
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
        let n = 23;
        let x: Vec<f64> = (0..n * n)
            .map(|i| ((i * 37) % 101) as f64 / 101.0 - 0.4)
            .collect();
        let rows: Vec<f64> = (0..3 * n).map(|i| ((i * 13) % 17) as f64 / 17.0).collect();
        let mut together = vec![0.0; 3 * n];
        matvec_rows(&x, n, &rows, &mut together);
        for r in 0..3 {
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
    fn transposed_matvec_matches_a_plain_loop() {
        let (stride, width, count) = (8, 5, 4);
        let t: Vec<f64> = (0..count * stride).map(|i| i as f64).collect();
        let v = [1.0, -2.0, 0.5, 3.0];
        let mut out = [9.0; 8];
        transposed_matvec(&t, stride, width, &v, &mut out);
        for (j, got) in out[..width].iter().enumerate() {
            let want: f64 = (0..count).map(|i| v[i] * t[i * stride + j]).sum();
            assert_eq!(*got, want);
        }
        assert_eq!(out[width], 9.0);
    }
}
