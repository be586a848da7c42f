"""An independent numpy implementation of the contract in docs/semantics.md.

Plain and slow on purpose: A is summed explicitly and every variance is a
Cholesky solve in float64. Thompson draws cannot be reproduced here (they come
from the engine's seeded stream), so `observe` takes them as an argument.
"""

from __future__ import annotations

import numpy as np


class Oracle:
    def __init__(
        self, dim, ridge=1.0, alpha=0.1, mode="ucb", scope="run", form="sqrt", normalize="none", first_row="bonus"
    ):
        self.dim, self.ridge, self.alpha = dim, ridge, alpha
        self.mode, self.scope, self.form, self.normalize = mode, scope, form, normalize
        self.first_row = first_row
        self.matrices: dict[int, np.ndarray] = {}
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def _key(self, env_id):
        return 0 if self.scope == "run" else int(env_id)

    def _matrix(self, env_id):
        key = self._key(env_id)
        if key not in self.matrices:
            self.matrices[key] = self.ridge * np.eye(self.dim)
        return self.matrices[key]

    def _first_rows_unpaid(self, beta, fresh):
        """With first_row "zero", no bonus for rows that met a matrix holding no rows."""
        beta = np.array(beta, dtype=np.float64)
        if self.first_row == "zero":
            beta[fresh] = 0.0
        return beta

    def variance(self, a, phi):
        c = np.linalg.cholesky(a)
        y = np.linalg.solve(c, phi)
        return float(y @ y)

    def _width(self, b):
        return np.sqrt(b) if self.form == "sqrt" else b

    def _raw(self, b, draws):
        width = self._width(b)
        return width if self.mode == "ucb" else np.asarray(draws) * width

    def _scaled(self, beta):
        if self.normalize == "std":
            return beta / np.sqrt(self.var + 1e-8)
        return beta

    def observe(self, rows, env_ids=None, draws=None):
        rows = np.atleast_2d(np.asarray(rows, dtype=np.float64))
        ids = np.zeros(len(rows), dtype=int) if env_ids is None else np.asarray(env_ids)
        b, fresh = np.empty(len(rows)), np.zeros(len(rows), bool)
        for i, (phi, env_id) in enumerate(zip(rows, ids)):
            fresh[i] = self._key(env_id) not in self.matrices
            a = self._matrix(env_id)
            b[i] = self.variance(a, phi)
            a += np.outer(phi, phi)
        beta = self._first_rows_unpaid(self._raw(b, draws), fresh)
        batch_mean, batch_var, n = beta.mean(), beta.var(), len(beta)
        delta = batch_mean - self.mean
        total = self.count + n
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.mean += delta * n / total
        self.var = m2 / total
        self.count = total
        return b, beta, self.alpha * self._scaled(beta)

    def query(self, rows, env_ids=None, draws=None):
        rows = np.atleast_2d(np.asarray(rows, dtype=np.float64))
        ids = np.zeros(len(rows), dtype=int) if env_ids is None else np.asarray(env_ids)
        b, fresh = np.empty(len(rows)), np.zeros(len(rows), bool)
        for i, (phi, env_id) in enumerate(zip(rows, ids)):
            fresh[i] = self._key(env_id) not in self.matrices
            a = self.matrices.get(self._key(env_id), self.ridge * np.eye(self.dim))
            b[i] = self.variance(a, phi)
        beta = self._first_rows_unpaid(self._raw(b, draws), fresh)
        return b, beta, self.alpha * self._scaled(beta)

    def end_episodes(self, env_ids):
        if self.scope == "episode":
            for env_id in np.atleast_1d(env_ids):
                self.matrices.pop(int(env_id), None)


def draws_of(out, form="sqrt"):
    """The standard-normal draws behind a Thompson result: beta / width(b)."""
    width = np.sqrt(out.variance) if form == "sqrt" else out.variance
    return out.bonus / width
