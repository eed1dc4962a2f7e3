"""CasADi functions evaluated in place on numpy arrays (``Function.buffer``): no DM conversions.

A call through CasADi's Python API converts every input to a DM and every output back (``full()``):
for the MPCs' small functions that conversion costs as much as the evaluation (a 20-node
linearisation: ~0.5 ms of conversions around ~0.3 ms of compiled code). :class:`InPlace` binds
preallocated numpy arrays to the function's argument and result slots once; a call copies the
inputs in, evaluates, and returns views of the result arrays.

Layout: CasADi stores a matrix column by column, so an ``(rows, cols)`` argument or result is a
numpy array of shape ``(cols, rows)`` here (its transpose, C-ordered); a column vector ``(n, 1)``
is shape ``(1, n)`` and accepts any array of ``n`` values. Every argument and result must be dense
(wrap sparse results in ``ca.densify``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np


class InPlace:
    """``fn`` evaluated on bound numpy buffers. The returned arrays are overwritten by the next call."""

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        self._args = [self._slot(fn.sparsity_in(i), f"argument {fn.name_in(i)!r}") for i in range(fn.n_in())]
        self._results = [self._slot(fn.sparsity_out(i), f"result {fn.name_out(i)!r}") for i in range(fn.n_out())]
        self._buffer, self._evaluate = fn.buffer()
        for i, array in enumerate(self._args):
            self._buffer.set_arg(i, memoryview(array))
        for i, array in enumerate(self._results):
            self._buffer.set_res(i, memoryview(array))

    def _index(self, name: str) -> int:
        names = self.fn.name_in()
        if name not in names:
            raise TypeError(f"{self.fn.name()} has no input {name!r} (inputs: {', '.join(names)})")
        return names.index(name)

    @staticmethod
    def _slot(sparsity: ca.Sparsity, what: str) -> np.ndarray:
        if not sparsity.is_dense():
            raise ValueError(f"InPlace needs dense slots; {what} is sparse (wrap it in ca.densify)")
        return np.zeros((sparsity.size2(), sparsity.size1()))

    def __call__(self, *args: np.ndarray, **named: np.ndarray) -> tuple[np.ndarray, ...]:
        """Evaluate with ``args`` in the function's order and ``named`` by input name; an argument not
        given keeps the value it had (zeros at first)."""
        if len(args) > len(self._args):
            raise TypeError(f"{self.fn.name()} takes {len(self._args)} arguments, got {len(args)}")
        for slot, value in zip(self._args, args, strict=False):
            slot[...] = np.reshape(value, slot.shape)
        for name, value in named.items():
            slot = self._args[self._index(name)]
            slot[...] = np.reshape(value, slot.shape)
        self._evaluate()
        status = self._buffer.ret()
        if status != 0:
            raise RuntimeError(f"{self.fn.name()} returned {status}")
        return tuple(self._results)
