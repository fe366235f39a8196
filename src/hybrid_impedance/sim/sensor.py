r"""Force sensor sampled at the control instants (``docs/theory.md §8``).

Reading = low-pass(true force + bias + Gaussian noise); a dropped sample
reads NaN (the controller must not pass it into its law).
"""

from __future__ import annotations

import numpy as np

from .._validation import positive

__all__ = ["ForceSensor"]


class ForceSensor:
    r"""Force sensor model.

    Args:
        noise_std: standard deviation of white Gaussian noise per axis [N].
        bias: constant offset per axis [N]: a scalar or (3,) (world frame).
        cutoff_hz: first-order low-pass cut-off [Hz]; ``None`` = no filter.
        dropout: probability in [0, 1) that a sample is lost (reads NaN).
        seed: seed of the sensor's own random generator (runs are reproducible).

    The filter is :math:`y_k = y_{k-1} + \alpha (u_k - y_{k-1})`,
    :math:`\alpha = T/(T + 1/(2\pi f_c))` at sample period T.
    """

    def __init__(
        self,
        *,
        noise_std: float = 0.0,
        bias: object = 0.0,
        cutoff_hz: float | None = None,
        dropout: float = 0.0,
        seed: int = 0,
    ) -> None:
        self.noise_std = positive("noise_std", noise_std, allow_zero=True)
        b = np.broadcast_to(np.asarray(bias, dtype=float), (3,)).copy()
        if not np.all(np.isfinite(b)):
            from ..errors import NonFiniteError

            raise NonFiniteError("bias")
        self.bias = b
        self.cutoff_hz = None if cutoff_hz is None else positive("cutoff_hz", cutoff_hz)
        self.dropout = positive("dropout", dropout, allow_zero=True, upper=0.999)
        self.seed = int(seed)
        self.reset()

    @property
    def ideal(self) -> bool:
        """True when the sensor returns the true force unchanged."""
        return self.noise_std == 0 and self.cutoff_hz is None and self.dropout == 0 and not self.bias.any()

    def reset(self) -> None:
        """Restart the random generator and the filter."""
        self._rng = np.random.default_rng(self.seed)
        self._y: np.ndarray | None = None

    def sample(self, force: np.ndarray, period: float) -> np.ndarray:
        """Read the sensor: ``force`` (k, 3) true forces [N] → (k, 3) reading, NaN rows if dropped."""
        if self.ideal:
            return force.copy()
        u = force + self.bias
        if self.noise_std > 0:
            u = u + self._rng.normal(0.0, self.noise_std, size=force.shape)
        if self.cutoff_hz is not None:
            if self._y is None:
                self._y = u.copy()
            else:
                alpha = period / (period + 1.0 / (2.0 * np.pi * self.cutoff_hz))
                self._y = self._y + alpha * (u - self._y)
            u = self._y.copy()
        if self.dropout > 0 and self._rng.random() < self.dropout:
            return np.full_like(u, np.nan)
        return u
