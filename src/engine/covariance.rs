//! One bandit's design matrix `A = λI + Σ φφᵀ`.
//!
//! The matrix is kept as an *anchor* inverse `X₀ = A₀⁻¹` plus the `k` rows
//! seen since (at most [`BLOCK`]). With `u_j = X₀ φ_j` and `I + M = S Sᵀ` the
//! Cholesky factor of the pending rows' `M_ij = φ_iᵀ X₀ φ_j`, Woodbury gives
//! for a new row `φ` (with `u = X₀φ`, `m_j = φᵀ u_j`, `h = S⁻¹ m`)
//!
//! `b = φᵀ A⁻¹ φ = φᵀu − |h|²`,
//!
//! and `[h, √(1 + b)]` is the next row of `S`. A row costs one matrix-vector
//! product and `O(k·d)` more, never an inversion. Rows of one batch share
//! the pass over `X₀`, yet each row's arithmetic is the same as if it came
//! alone, so batching never changes a result. Every [`BLOCK`] rows the block
//! is folded into the anchor, `X₀ ← X₀ − Zᵀ Z` with `Z = S⁻¹ U`, as one
//! matrix product.
//!
//! Woodbury folds drift, so the exact `A` is accumulated beside the anchor
//! (one lower-triangular rank-k product per fold) and every
//! [`reanchor_interval`] rows the anchor is recomputed from it by Cholesky.

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use super::kernels::{
    dot, forward_solve, forward_substitution_rows, lower_rank_update, matvec_rows, mirror_lower,
    transposed_matvec_rows, Strided,
};
use crate::error::{Error, Result};

/// Rows kept beside the anchor before they are folded into it.
pub const BLOCK: usize = 64;

/// Rows of a query that share one pass over the anchor.
const QUERY_CHUNK: usize = 16;

/// Rows between two recomputations of the anchor from the exact matrix.
///
/// The recomputation costs `O(d³)`; this spacing keeps it to a few percent of
/// the `O(d²)`-per-row work, while drift stays orders of magnitude under the
/// contract's 1e-6 bound (see the accuracy tests).
pub fn reanchor_interval(dim: usize) -> u64 {
    (32 * dim as u64).max(4096)
}

/// The state of one design matrix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Covariance {
    /// `X₀ = A₀⁻¹`, both triangles.
    anchor: DMatrix<f64>,
    /// `A₀ = λI + Σ φφᵀ` over every folded row (lower triangle).
    exact: DMatrix<f64>,
    /// Rows since the last fold, row-major.
    pending: Vec<f64>,
    /// `d×BLOCK` row-major: column `j` is `u_j = X₀ φ_j` of pending row `j`.
    projected: Vec<f64>,
    /// `S`, row-major `BLOCK×BLOCK`; its first `k` rows are set.
    factor: Vec<f64>,
    /// Rows folded since the anchor was last recomputed.
    since_anchor: u64,
}

impl Covariance {
    /// `A = λI` for embeddings of length `dim`.
    pub fn new(dim: usize, ridge: f64) -> Self {
        Covariance {
            anchor: DMatrix::from_diagonal_element(dim, dim, 1.0 / ridge),
            exact: DMatrix::from_diagonal_element(dim, dim, ridge),
            pending: Vec::with_capacity(BLOCK * dim),
            projected: vec![0.0; dim * BLOCK],
            factor: vec![0.0; BLOCK * BLOCK],
            since_anchor: 0,
        }
    }

    /// The embedding length.
    pub fn dim(&self) -> usize {
        self.anchor.nrows()
    }

    fn pending_rows(&self) -> usize {
        self.pending.len() / self.dim()
    }

    /// `b = φᵀ A⁻¹ φ` for each row of `rows` (row-major), without updating.
    pub fn variances(&self, rows: &[f64]) -> Vec<f64> {
        let dim = self.dim();
        let k = self.pending_rows();
        let mut u = vec![0.0; QUERY_CHUNK * dim];
        let mut m = vec![0.0; BLOCK];
        let mut out = Vec::with_capacity(rows.len() / dim);
        for chunk in rows.chunks(QUERY_CHUNK * dim) {
            let u = &mut u[..chunk.len()];
            matvec_rows(self.anchor.as_slice(), dim, chunk, u);
            for (phi, u) in chunk.chunks_exact(dim).zip(u.chunks_exact(dim)) {
                transposed_matvec_rows(&self.projected, BLOCK, k, phi, dim, &mut m);
                out.push(self.variance(phi, u, &mut m, k));
            }
        }
        out
    }

    /// Observes `rows` (row-major) in order, appending each row's `b` (taken
    /// before its own update) to `variances`.
    pub fn observe(&mut self, mut rows: &[f64], variances: &mut Vec<f64>) {
        let dim = self.dim();
        let mut u = vec![0.0; BLOCK.min(rows.len() / dim) * dim];
        let mut m = vec![0.0; BLOCK.min(rows.len() / dim) * BLOCK];
        while !rows.is_empty() {
            // Rows up to the next fold share the anchor: project them all,
            // store their `u`, then take each row's products with the
            // pending rows before it.
            let base = self.pending_rows();
            let take = (BLOCK - base).min(rows.len() / dim);
            let (chunk, rest) = rows.split_at(take * dim);
            let u = &mut u[..chunk.len()];
            let m = &mut m[..take * BLOCK];
            matvec_rows(self.anchor.as_slice(), dim, chunk, u);
            for (i, line) in self.projected.chunks_exact_mut(BLOCK).enumerate() {
                for (r, value) in line[base..base + take].iter_mut().enumerate() {
                    *value = u[r * dim + i];
                }
            }
            transposed_matvec_rows(&self.projected, BLOCK, base, chunk, dim, m);
            let pairs = chunk.chunks_exact(dim).zip(u.chunks_exact(dim));
            for (r, (phi, u)) in pairs.enumerate() {
                let h = &mut m[r * BLOCK..(r + 1) * BLOCK];
                let b = self.variance(phi, u, h, base + r);
                self.push(phi, h, b);
                variances.push(b);
            }
            if self.pending_rows() == BLOCK {
                self.fold();
            }
            rows = rest;
        }
    }

    /// `b` for one row given `u = X₀φ` and `m_j = φ · u_j` for the `k`
    /// pending rows; turns `m` into `h = S⁻¹m` in place.
    fn variance(&self, phi: &[f64], u: &[f64], h: &mut [f64], k: usize) -> f64 {
        let b = dot(phi, u) - forward_solve(&self.factor, BLOCK, k, h);
        // A quadratic form of a positive definite matrix; only rounding can
        // take it below zero.
        b.max(0.0)
    }

    /// Appends a row, whose `u` is already stored, with its `h` and `b`.
    fn push(&mut self, phi: &[f64], h: &[f64], b: f64) {
        let k = self.pending_rows();
        let row = &mut self.factor[k * BLOCK..(k + 1) * BLOCK];
        row[..k].copy_from_slice(&h[..k]);
        row[k] = (1.0 + b).sqrt();
        self.pending.extend_from_slice(phi);
    }

    /// Folds the pending rows into the anchor and the exact matrix.
    fn fold(&mut self) {
        let dim = self.dim();
        let k = self.pending_rows();
        // Z = S⁻¹ U on contiguous rows of U, read out of the transposed store.
        let mut z = vec![0.0; k * dim];
        for (i, line) in self.projected.chunks_exact(BLOCK).enumerate() {
            for (j, &value) in line[..k].iter().enumerate() {
                z[j * dim + i] = value;
            }
        }
        forward_substitution_rows(&self.factor, BLOCK, k, &mut z, dim);
        // X₀ −= Zᵀ Z and A₀ += Φᵀ Φ on the lower triangles, then mirror X₀.
        let columns = |values| Strided {
            values,
            rows: dim,
            columns: k,
            row_stride: 1,
            column_stride: dim,
        };
        lower_rank_update(&mut self.anchor, -1.0, columns(&z));
        lower_rank_update(&mut self.exact, 1.0, columns(&self.pending));
        mirror_lower(self.anchor.as_mut_slice(), dim);
        self.pending.clear();
        self.since_anchor += k as u64;
        if self.since_anchor >= reanchor_interval(dim) {
            self.reanchor();
        }
    }

    /// Recomputes the anchor from the exact matrix, discarding drift.
    fn reanchor(&mut self) {
        let mut exact = self.exact.clone();
        exact.fill_upper_triangle_with_lower_triangle();
        // `exact` is λI plus outer products, positive definite for λ > 0;
        // should rounding ever break that, the Woodbury anchor stays.
        if let Some(cholesky) = exact.cholesky() {
            self.anchor = cholesky.inverse();
        }
        self.since_anchor = 0;
    }

    /// Checks that deserialised parts fit together, so a crafted state can
    /// never make later calls panic.
    pub(crate) fn check(&self, dim: usize) -> Result<()> {
        let square = |m: &DMatrix<f64>| m.nrows() == dim && m.ncols() == dim;
        if !square(&self.anchor) || !square(&self.exact) {
            return Err(Error::InvalidState(format!(
                "covariance matrices are not {dim}x{dim}"
            )));
        }
        let rows = self.pending.len();
        if !rows.is_multiple_of(dim)
            || rows >= BLOCK * dim
            || self.projected.len() != dim * BLOCK
            || self.factor.len() != BLOCK * BLOCK
        {
            return Err(Error::InvalidState(
                "covariance has malformed pending rows".into(),
            ));
        }
        if self.since_anchor >= reanchor_interval(dim) {
            return Err(Error::InvalidState(
                "covariance is past its re-anchoring point".into(),
            ));
        }
        let k = rows / dim;
        let finite = [
            self.anchor.as_slice(),
            self.exact.as_slice(),
            &self.pending,
            &self.projected,
            &self.factor,
        ]
        .iter()
        .all(|part| part.iter().all(|v| v.is_finite()));
        let pivots = (0..k).all(|i| self.factor[i * BLOCK + i] >= 1.0);
        if !finite || !pivots {
            return Err(Error::InvalidState(
                "covariance has non-finite entries or bad pivots".into(),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `φᵀ A⁻¹ φ` by a Cholesky solve of the explicitly summed `A`.
    fn exact_variance(rows: &[f64], dim: usize, ridge: f64, phi: &[f64]) -> f64 {
        let mut a = DMatrix::from_diagonal_element(dim, dim, ridge);
        for r in rows.chunks(dim) {
            let v = nalgebra::DVector::from_column_slice(r);
            a += &v * v.transpose();
        }
        let v = nalgebra::DVector::from_column_slice(phi);
        let x = a.cholesky().unwrap().solve(&v);
        v.dot(&x)
    }

    fn pseudo_random_rows(count: usize, dim: usize, mut state: u64) -> Vec<f64> {
        (0..count * dim)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn in_order_variances_match_an_explicit_solve() {
        for dim in [1, 5, 70] {
            let rows = pseudo_random_rows(300, dim, 7);
            let mut cov = Covariance::new(dim, 0.5);
            let mut got = Vec::new();
            cov.observe(&rows, &mut got);
            for (i, b) in got.iter().enumerate() {
                let want =
                    exact_variance(&rows[..i * dim], dim, 0.5, &rows[i * dim..(i + 1) * dim]);
                assert!(
                    (b - want).abs() <= 1e-9 * want,
                    "d {dim} row {i}: {b} vs {want}"
                );
            }
        }
    }

    #[test]
    fn reanchoring_keeps_the_exact_matrix_and_inverse_consistent() {
        let dim = 3;
        let count = reanchor_interval(dim) as usize + 10;
        let rows = pseudo_random_rows(count, dim, 11);
        let mut cov = Covariance::new(dim, 1.0);
        cov.observe(&rows, &mut Vec::new());
        assert_eq!(cov.since_anchor, 0);
        assert_eq!(cov.pending_rows(), 10);
        let probe = [0.3, -0.2, 0.9];
        let want = exact_variance(&rows, dim, 1.0, &probe);
        let b = cov.variances(&probe)[0];
        assert!((b - want).abs() <= 1e-9 * want, "{b} vs {want}");
    }
}
