"""Azzalini's skew-normal distribution as a batched ``torch.distributions.Distribution``.

Used by the skew-normal exploration policy of docs/spec.md §A4 (location ``A(s)``,
scale ``sigma``, state-dependent shape ``gamma(s)``).

Reference: A. Azzalini (1985), "A class of distributions which includes the
normal ones", Scandinavian Journal of Statistics 12(2), 171-178.
"""

from __future__ import annotations

import math
from numbers import Number

import numpy as np
import torch
from torch.distributions import Distribution, constraints
from torch.distributions.utils import broadcast_all

__all__ = ["SkewNormal", "owens_t"]

_LOG2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_SQRT_2_OVER_PI = math.sqrt(2.0 / math.pi)

# Gauss-Legendre rule on [-1, 1] for Owen's T with |a| <= 1 (float64).
_GL_NODES_NP, _GL_WEIGHTS_NP = np.polynomial.legendre.leggauss(48)
_GL_NODES = torch.from_numpy(_GL_NODES_NP.copy())
_GL_WEIGHTS = torch.from_numpy(_GL_WEIGHTS_NP.copy())


def _owens_t_small_a(h: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """Owen's T for ``|a| <= 1`` by Gauss-Legendre quadrature (float64 in, float64 out).

    With ``x = tan(theta)``: ``T(h, a) = 1/(2 pi) * int_0^{atan a} exp(-h^2 / (2 cos^2 theta)) dtheta``;
    on ``|theta| <= pi/4`` the integrand is smooth, so a fixed 48-point rule is
    accurate to ~1e-15 absolute.
    """
    nodes = _GL_NODES.to(device=h.device)
    weights = _GL_WEIGHTS.to(device=h.device)
    upper = torch.atan(a).unsqueeze(-1)  # [..., 1]
    theta = 0.5 * upper * (nodes + 1.0)  # [..., n]
    integrand = torch.exp(-0.5 * h.unsqueeze(-1) ** 2 / torch.cos(theta) ** 2)
    return 0.5 * upper.squeeze(-1) * (integrand * weights).sum(-1) / (2.0 * math.pi)


def owens_t(h: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """Owen's T function ``T(h, a) = 1/(2 pi) int_0^a exp(-h^2 (1 + x^2) / 2) / (1 + x^2) dx``.

    Broadcasting, differentiable, computed in float64 and returned in the
    promoted floating dtype of the inputs. For ``|a| > 1`` uses Owen's identity
    ``T(h, a) = G(h)/2 + G(ah)/2 - G(h) G(ah) - T(ah, 1/a)`` (``h >= 0``,
    ``a > 0``, ``G`` = standard normal cdf) together with ``T(-h, a) = T(h, a)``
    and ``T(h, -a) = -T(h, a)``. Absolute error ~1e-15 (checked against
    ``scipy.special.owens_t``).
    """
    h, a = broadcast_all(h, a)
    out_dtype = h.dtype if h.is_floating_point() else torch.get_default_dtype()
    h64 = h.to(torch.float64).abs()
    a64 = a.to(torch.float64)
    sign = torch.sign(a64)
    aa = a64.abs()
    small = aa <= 1.0
    t_small = _owens_t_small_a(h64, torch.where(small, aa, torch.ones_like(aa)))
    inv = 1.0 / torch.where(small, torch.ones_like(aa), aa)
    ah = torch.where(small, torch.zeros_like(h64), aa * h64)
    g_h = torch.special.ndtr(h64)
    g_ah = torch.special.ndtr(ah)
    t_large = 0.5 * g_h + 0.5 * g_ah - g_h * g_ah - _owens_t_small_a(ah, inv)
    return (sign * torch.where(small, t_small, t_large)).to(out_dtype)


class SkewNormal(Distribution):
    """Azzalini's (1985) skew-normal distribution, batched and broadcasting like ``Normal``.

    Density: ``f(x) = (2 / omega) * phi(z) * Phi(alpha * z)``, ``z = (x - xi) / omega``,
    with ``phi``/``Phi`` the standard normal pdf/cdf. The parametrisation matches
    ``scipy.stats.skewnorm(a=skew, loc=loc, scale=scale)``; ``skew = 0`` is
    ``Normal(loc, scale)``.

    Args:
        loc: location ``xi`` (tensor or float, any shape; broadcast with the others).
        scale: scale ``omega > 0``.
        skew: shape ``alpha`` (real; positive skews right).
        validate_args: as in ``torch.distributions``.

    Shapes: ``batch_shape`` is the broadcast shape of the three parameters,
    ``event_shape`` is ``()``. ``sample``/``rsample(sample_shape)`` return
    ``sample_shape + batch_shape``; ``log_prob``/``cdf(value)`` broadcast
    ``value`` against ``batch_shape``.

    Sampling (reparameterised, differentiable in all three parameters):
    ``delta = alpha / sqrt(1 + alpha^2)``; ``u0, v ~ N(0, 1)`` iid;
    ``u1 = delta u0 + sqrt(1 - delta^2) v``; ``z = u1 if u0 >= 0 else -u1``;
    ``x = loc + scale z``. ``sample``/``rsample`` use torch's global RNG;
    :meth:`sample_with` takes an explicit ``torch.Generator``.

    ``cdf`` IS implemented: ``F(x) = Phi(z) - 2 T(z, alpha)`` with Owen's T
    (:func:`owens_t`, Gauss-Legendre quadrature in float64), accurate to
    ~1e-12 absolute vs ``scipy.stats.skewnorm.cdf``. ``icdf`` and ``entropy``
    are not implemented (``NotImplementedError``).
    """

    arg_constraints = {"loc": constraints.real, "scale": constraints.positive, "skew": constraints.real}
    support = constraints.real
    has_rsample = True

    def __init__(
        self,
        loc: torch.Tensor | float,
        scale: torch.Tensor | float,
        skew: torch.Tensor | float,
        validate_args: bool | None = None,
    ) -> None:
        self.loc, self.scale, self.skew = broadcast_all(loc, scale, skew)
        if isinstance(loc, Number) and isinstance(scale, Number) and isinstance(skew, Number):
            batch_shape = torch.Size()
        else:
            batch_shape = self.loc.size()
        super().__init__(batch_shape, validate_args=validate_args)

    def expand(self, batch_shape: torch.Size | tuple[int, ...], _instance: SkewNormal | None = None) -> SkewNormal:
        new = self._get_checked_instance(SkewNormal, _instance)
        batch_shape = torch.Size(batch_shape)
        new.loc = self.loc.expand(batch_shape)
        new.scale = self.scale.expand(batch_shape)
        new.skew = self.skew.expand(batch_shape)
        super(SkewNormal, new).__init__(batch_shape, validate_args=False)
        new._validate_args = self._validate_args
        return new

    # -- moments -----------------------------------------------------------------
    @property
    def delta(self) -> torch.Tensor:
        """``delta = alpha / sqrt(1 + alpha^2)`` in ``(-1, 1)``, shape ``batch_shape``."""
        return self.skew / torch.sqrt(1.0 + self.skew**2)

    @property
    def mean(self) -> torch.Tensor:
        """``loc + scale * delta * sqrt(2 / pi)``."""
        return self.loc + self.scale * self.delta * _SQRT_2_OVER_PI

    @property
    def variance(self) -> torch.Tensor:
        """``scale^2 * (1 - 2 delta^2 / pi)``."""
        return self.scale**2 * (1.0 - 2.0 * self.delta**2 / math.pi)

    @property
    def stddev(self) -> torch.Tensor:
        return self.variance.sqrt()

    # -- sampling ----------------------------------------------------------------
    def _draw(self, sample_shape: torch.Size | tuple[int, ...], generator: torch.Generator | None) -> torch.Tensor:
        shape = self._extended_shape(torch.Size(sample_shape))
        kw = {"dtype": self.loc.dtype, "device": self.loc.device}
        u0 = torch.randn(shape, generator=generator, **kw)
        v = torch.randn(shape, generator=generator, **kw)
        root = torch.rsqrt(1.0 + self.skew**2)  # sqrt(1 - delta^2), stable for large |alpha|
        u1 = self.skew * root * u0 + root * v
        z = torch.where(u0 >= 0, u1, -u1)
        return self.loc + self.scale * z

    def rsample(self, sample_shape: torch.Size | tuple[int, ...] = torch.Size()) -> torch.Tensor:
        """Reparameterised sample of shape ``sample_shape + batch_shape`` (global RNG)."""
        return self._draw(sample_shape, None)

    def sample_with(
        self, generator: torch.Generator, sample_shape: torch.Size | tuple[int, ...] = torch.Size()
    ) -> torch.Tensor:
        """Sample (no gradient) of shape ``sample_shape + batch_shape`` drawn from ``generator``.

        Two calls with generators seeded alike give identical samples. The
        generator's device must match the parameters' device.
        """
        with torch.no_grad():
            return self._draw(sample_shape, generator)

    # -- densities ---------------------------------------------------------------
    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """``log 2 - log scale + log phi(z) + log Phi(skew z)`` (``log Phi`` via ``torch.special.log_ndtr``)."""
        if self._validate_args:
            self._validate_sample(value)
        z = (value - self.loc) / self.scale
        return _LOG2 - torch.log(self.scale) - 0.5 * z**2 - _HALF_LOG_2PI + torch.special.log_ndtr(self.skew * z)

    def cdf(self, value: torch.Tensor) -> torch.Tensor:
        """``Phi(z) - 2 T(z, skew)`` with Owen's T, computed in float64, returned in the parameters' dtype."""
        if self._validate_args:
            self._validate_sample(value)
        z = ((value - self.loc) / self.scale).to(torch.float64)
        out = torch.special.ndtr(z) - 2.0 * owens_t(z, self.skew.to(torch.float64))
        return out.clamp(0.0, 1.0).to(torch.promote_types(self.loc.dtype, torch.as_tensor(value).dtype))
