"""``RollingMean``: the mean of the last n pushed values (scalars or fixed-shape arrays), O(1) per push -
the credibility meter's H-step term and the noise meter's products both average this way."""

from __future__ import annotations

import numpy as np


class RollingMean:
    """Mean of the last ``n`` pushed values, O(1) per push (ring + running sum, re-summed every n pushes
    because running sums drift). ``shape`` () for scalars, else the shape of each pushed array."""

    def __init__(self, n: int, shape: tuple[int, ...] = ()) -> None:
        if n < 1:
            raise ValueError("rolling window must be >= 1")
        self.n = int(n)
        self.shape = tuple(shape)
        self._v = np.zeros((self.n, *self.shape))
        self.reset()

    def reset(self) -> None:
        self._v[:] = 0.0
        self._i = self.count = self._pushes = 0
        self._sum = np.zeros(self.shape) if self.shape else 0.0

    def push(self, v) -> None:
        if self.count >= self.n:
            self._sum -= self._v[self._i]
        else:
            self.count += 1
        self._v[self._i] = v
        self._sum += v
        self._i = (self._i + 1) % self.n
        self._pushes += 1
        if self._pushes % self.n == 0:
            s = self._v[: self.count].sum(axis=0)
            self._sum = s if self.shape else float(s)

    @property
    def total(self):
        """The raw running sum of the values in the window (arrays: per element)."""
        return self._sum

    @property
    def mean(self) -> float:
        """Scalar windows of non-negative values (error norms): the mean, clipped at 0 against the running
        sum's rounding; NaN when empty."""
        return max(0.0, self._sum) / self.count if self.count else float("nan")
