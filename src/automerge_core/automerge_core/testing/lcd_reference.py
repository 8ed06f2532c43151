"""Sequence matching written the straightforward way: what the tests and the association
bench compare automerge_core.server.lcd.PairMatcher against.

The cells are those of PairMatcher (the same float32 GEMM per block, ``1 - G``, the
windows added in the same order), so an optimization that keeps the results keeps every
bit of the minima, their keyframes, the candidates and the hypotheses (the pair's cost
statistics up to the order of float64 additions). It is the code PairMatcher had before
the association bench's figures of 2026-12-17 (docs/results.md): a new difference matrix
per block, the reverse windows through a flipped view, numpy's argmin along both axes.
"""

from __future__ import annotations

import numpy as np

from automerge_core.server.lcd import LcdConfig, PairMatcher

__all__ = ["ReferencePairMatcher", "reference_sequence_costs"]


def reference_sequence_costs(D_ext: np.ndarray, length: int) -> np.ndarray:
    """Mean of ``D_ext`` along slope +1 windows of ``length`` cells, (R, C) from
    (R + length - 1, C + length - 1)."""
    R = D_ext.shape[0] - length + 1
    C = D_ext.shape[1] - length + 1
    out = D_ext[:R, :C].copy()
    for k in range(1, length):
        out += D_ext[k:k + R, k:k + C]
    out *= 1.0 / length
    return out


class ReferencePairMatcher(PairMatcher):
    """PairMatcher with the straightforward cost computation (same interface, same results)."""

    def __init__(self, seg_a: str, seg_b: str, config: LcdConfig, *, block_cells: int = 8_000_000):
        super().__init__(seg_a, seg_b, config, block_cells=block_cells)

    def _merge(self, direction: str, S: np.ndarray, r0: int, c0: int) -> None:
        st = self.state[direction]
        ra = np.argmin(S, axis=1)
        rv = S[np.arange(S.shape[0]), ra]
        rows = slice(r0, r0 + S.shape[0])
        better = rv < st.row_val[rows]
        st.row_val[rows] = np.where(better, rv, st.row_val[rows])
        st.row_arg[rows] = np.where(better, ra + c0, st.row_arg[rows])
        ca = np.argmin(S, axis=0)
        cv = S[ca, np.arange(S.shape[1])]
        cols = slice(c0, c0 + S.shape[1])
        better = cv < st.col_val[cols]
        st.col_val[cols] = np.where(better, cv, st.col_val[cols])
        st.col_arg[cols] = np.where(better, ca + r0, st.col_arg[cols])

    def _compute(self, A: np.ndarray, B: np.ndarray, rows: tuple[int, int], cols: tuple[int, int]) -> None:
        h = self.config.sequence_length // 2
        L = self.config.sequence_length
        r_lo, r_hi = rows
        c_lo, c_hi = cols
        if r_hi <= r_lo or c_hi <= c_lo:
            return
        step_c = max(256, self.block_cells // max(1, r_hi - r_lo + L))
        for c0 in range(c_lo, c_hi, step_c):
            c1 = min(c_hi, c0 + step_c)
            D = 1.0 - A[r_lo - h:r_hi + h] @ B[c0 - h:c1 + h].T
            Sf = reference_sequence_costs(D, L)
            # reverse: S_r[i, j] = mean_k D[i+k, j-k] = forward costs of D with flipped columns
            Sr = reference_sequence_costs(D[:, ::-1], L)[:, ::-1]
            self._merge("same", Sf, r_lo, c0)
            self._merge("reverse", Sr, r_lo, c0)
            self.cost_sum += float(Sf.sum(dtype=np.float64)) + float(Sr.sum(dtype=np.float64))
            self.cost_sq_sum += float(np.einsum("ij,ij->", Sf, Sf, dtype=np.float64)
                                      + np.einsum("ij,ij->", Sr, Sr, dtype=np.float64))
            self.cost_count += 2 * Sf.size
