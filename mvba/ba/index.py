"""Factor ids grouped by an integer key (a pose or a point), appendable, so that the solver finds
the factors of a few variables without a pass over all factors.

A compressed (CSR) part holds the older factors sorted by key; the newest ones sit in an unsorted
tail that is merged in once it outgrows an eighth of the compressed part (a linear-time counting
merge, so appending costs O(1) amortised per factor and a lookup O(result + tail)).
"""
from __future__ import annotations

import numpy as np

__all__ = ["FactorIndex"]


class FactorIndex:
    """Factor ids by key. `add(keys, ids)`; `of(keys) -> ids` (sorted, unique keys given)."""

    def __init__(self, min_tail: int = 32768):
        self.min_tail = int(min_tail)
        self.indptr = np.zeros(1, np.int64)       # CSR over keys 0..len(indptr)-2
        self.ids = np.zeros(0, np.int64)
        self.tail_keys: list[np.ndarray] = []
        self.tail_ids: list[np.ndarray] = []
        self.tail_n = 0

    def add(self, keys: np.ndarray, ids: np.ndarray) -> None:
        if len(keys) == 0:
            return
        self.tail_keys.append(np.asarray(keys, np.int64))
        self.tail_ids.append(np.asarray(ids, np.int64))
        self.tail_n += len(keys)
        if self.tail_n > max(self.min_tail, len(self.ids) // 8):
            self._merge()

    def _tail(self) -> tuple[np.ndarray, np.ndarray]:
        if len(self.tail_keys) > 1:
            self.tail_keys = [np.concatenate(self.tail_keys)]
            self.tail_ids = [np.concatenate(self.tail_ids)]
        if not self.tail_keys:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return self.tail_keys[0], self.tail_ids[0]

    def _merge(self) -> None:
        tk, ti = self._tail()
        nk = max(len(self.indptr) - 1, int(tk.max()) + 1 if len(tk) else 0)
        old_cnt = np.diff(self.indptr)
        old_cnt = np.r_[old_cnt, np.zeros(nk - len(old_cnt), np.int64)]
        tail_cnt = np.bincount(tk, minlength=nk)
        new_ptr = np.r_[0, np.cumsum(old_cnt + tail_cnt)].astype(np.int64)
        out = np.empty(new_ptr[-1], np.int64)
        # old entries keep their order within a key and move by the tail entries of lower keys
        shift = new_ptr[:-1] - np.r_[0, np.cumsum(old_cnt)[:-1]]
        out[np.arange(len(self.ids)) + np.repeat(shift, old_cnt)] = self.ids
        o = np.argsort(tk, kind="stable")
        tk, ti = tk[o], ti[o]
        rank = np.arange(len(tk)) - np.searchsorted(tk, tk, side="left")
        out[new_ptr[tk] + old_cnt[tk] + rank] = ti
        self.indptr, self.ids = new_ptr, out
        self.tail_keys, self.tail_ids, self.tail_n = [], [], 0

    def of(self, keys: np.ndarray) -> np.ndarray:
        """Ids of all factors with a key in `keys` (unique), sorted."""
        keys = np.asarray(keys, np.int64)
        if len(keys) == 0:
            return np.zeros(0, np.int64)
        nk = len(self.indptr) - 1
        kk = keys[keys < nk]
        s, e = self.indptr[kk], self.indptr[kk + 1]
        cnt = e - s
        tot = int(cnt.sum())
        parts = []
        if tot:
            base = np.repeat(s - np.r_[0, np.cumsum(cnt)[:-1]], cnt)
            parts.append(self.ids[base + np.arange(tot)])
        tk, ti = self._tail()
        if len(tk):
            mask = np.zeros(max(int(keys.max()), int(tk.max())) + 1, bool)
            mask[keys] = True
            parts.append(ti[mask[tk]])
        if not parts:
            return np.zeros(0, np.int64)
        return np.sort(np.concatenate(parts))
