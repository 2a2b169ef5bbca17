"""Normalised radial-basis-function (RBF) features on a grid of centres.

Source: docs/spec.md §A3 (function approximation of the AUV pipeline-following paper).
The paper writes ``psi_i = exp(-beta ||x - c_i||^2) / sum_j exp(-beta ||x - c_j||^2)``
and speaks of a width *vector*; read per dimension this is

    psi_i(x) = exp(-sum_d (x_d - c_{i,d})^2 / sigma_d^2)
               / sum_j exp(-sum_d (x_d - c_{j,d})^2 / sigma_d^2)

with the centres ``c_i`` forming the full grid (Cartesian product) of the
per-dimension centre lists. Because both the Gaussian and the grid factorise
over dimensions, the normalised feature vector is the outer product of one
normalised 1-D Gaussian vector per dimension; :class:`NormalisedRBF` computes
it that way, which is cheap and numerically safe.

Module constants hold the paper's grids (docs/spec.md §A3/A4): :data:`PAPER_STATE_CENTRES`
(x1, y1, x2 in metres, u in m/s; 7*6*7*6 = 1764 features) and
:data:`PAPER_ACTION_CENTRES_DEG` (waypoint angle, degrees, the 12 printed
positions; use :func:`paper_action_centres_rad` for radians).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

__all__ = [
    "NormalisedRBF",
    "PAPER_STATE_CENTRES",
    "PAPER_ACTION_CENTRES_DEG",
    "paper_action_centres_rad",
    "default_widths",
]

#: Paper state grid (docs/spec.md §A3), one list per state dimension, in this order:
#: ``x1`` [m] and ``y1`` [m] of the far endpoint of the visible pipe segment,
#: ``x2`` [m] of the near endpoint (camera/vehicle frame), surge speed ``u`` [m/s].
#: 7 * 6 * 7 * 6 = 1764 basis functions.
PAPER_STATE_CENTRES: list[list[float]] = [
    [-1.0, -0.8, -0.4, 0.0, 0.4, 0.8, 1.0],  # x1 [m]
    [0.0, 0.375, 1.125, 1.875, 2.625, 3.0],  # y1 [m]
    [-1.0, -0.8, -0.4, 0.0, 0.4, 0.8, 1.0],  # x2 [m]
    [-0.25, -0.156, 0.031, 0.219, 0.406, 0.5],  # u [m/s]
]

#: Paper action centres (docs/spec.md §A4, continuous SARSA), waypoint angle in degrees:
#: endpoints and midpoints of 10 cells of 18 deg, the 12 printed positions.
#: (The paper's total 22 932 = 13 * 1764 implies 13; this is the printed list.)
PAPER_ACTION_CENTRES_DEG: list[float] = [-90.0, -81.0, -63.0, -45.0, -27.0, -9.0, 9.0, 27.0, 45.0, 63.0, 81.0, 90.0]


def paper_action_centres_rad() -> list[float]:
    """:data:`PAPER_ACTION_CENTRES_DEG` converted to radians (a new list of 12 floats)."""
    return [math.radians(a) for a in PAPER_ACTION_CENTRES_DEG]


def _check_centres(centres: Sequence[Sequence[float]]) -> list[list[float]]:
    if len(centres) == 0:
        raise ValueError("NormalisedRBF: `centres` must contain at least one dimension, got an empty sequence")
    out: list[list[float]] = []
    for d, c in enumerate(centres):
        cd = [float(v) for v in c]
        if len(cd) == 0:
            raise ValueError(f"NormalisedRBF: centres of dimension {d} are empty")
        if not all(math.isfinite(v) for v in cd):
            raise ValueError(f"NormalisedRBF: centres of dimension {d} must be finite, got {cd}")
        if any(b <= a for a, b in zip(cd[:-1], cd[1:])):
            raise ValueError(f"NormalisedRBF: centres of dimension {d} must be strictly increasing, got {cd}")
        out.append(cd)
    return out


def default_widths(centres: Sequence[Sequence[float]]) -> list[float]:
    """Default width per dimension: half the largest gap between neighbouring centres.

    docs/spec.md §A3: "half the largest distance between centres", read as neighbouring
    centres. Same units as the centres. Raises ``ValueError`` for a dimension
    with a single centre (no gap: pass widths explicitly).
    """
    cs = _check_centres(centres)
    widths = []
    for d, c in enumerate(cs):
        if len(c) < 2:
            raise ValueError(
                f"NormalisedRBF: dimension {d} has a single centre, so no default width exists; pass `widths`"
            )
        widths.append(0.5 * max(b - a for a, b in zip(c[:-1], c[1:])))
    return widths


class NormalisedRBF(torch.nn.Module):
    """Normalised Gaussian RBF features on the full grid of per-dimension centres.

    Args:
        centres: ``centres[d]`` is the strictly increasing 1-D list of centres of
            input dimension ``d`` (``D = len(centres)`` dimensions), in that
            dimension's units (e.g. :data:`PAPER_STATE_CENTRES`, metres and m/s).
        widths: ``sigma_d`` per dimension (``D`` positive numbers, same units as
            the centres). Default: half the largest gap between neighbouring
            centres of each dimension (docs/spec.md §A3), see :func:`default_widths`.

    Attributes:
        n_features: ``prod(len(c) for c in centres)``.
        centres: list of ``D`` 1-D buffers (``centres_0``, ``centres_1``, ...).
        widths: buffer of shape ``[D]``.

    ``forward(x)`` maps ``x: [..., D]`` to ``psi: [..., n_features]`` with
    ``psi_i(x) = exp(-sum_d (x_d - c_{i,d})^2 / sigma_d^2) / sum_j exp(...)``.
    Feature index ``i`` enumerates the grid in C order (last dimension fastest):
    ``i = ((k_0 * n_1 + k_1) * n_2 + k_2) ...`` for per-dimension centre
    indices ``k_d``. Computed separably: per dimension a 1-D softmax of the
    exponents (the max exponent, i.e. that of the nearest centre, is subtracted
    in an overflow-free form before ``exp``), then an outer product over
    dimensions. Every per-dimension vector contains a 1 before normalisation,
    so the features are positive where not underflowing and sum to 1 for any
    finite input, however far outside the grid (there they approach a one-hot
    on the nearest grid corner). Differentiable in ``x``.
    Computation uses ``x``'s floating dtype (integer inputs use the buffers' dtype).
    """

    widths: torch.Tensor

    def __init__(self, centres: Sequence[Sequence[float]], widths: Sequence[float] | None = None) -> None:
        super().__init__()
        cs = _check_centres(centres)
        if widths is None:
            ws = default_widths(cs)
        else:
            ws = [float(w) for w in widths]
            if len(ws) != len(cs):
                raise ValueError(f"NormalisedRBF: got {len(ws)} widths for {len(cs)} dimensions")
            if not all(math.isfinite(w) and w > 0 for w in ws):
                raise ValueError(f"NormalisedRBF: widths must be finite and positive, got {ws}")
        self.n_dims: int = len(cs)
        self.sizes: tuple[int, ...] = tuple(len(c) for c in cs)
        self.n_features: int = math.prod(self.sizes)
        for d, c in enumerate(cs):
            self.register_buffer(f"centres_{d}", torch.tensor(c, dtype=torch.get_default_dtype()))
        self.register_buffer("widths", torch.tensor(ws, dtype=torch.get_default_dtype()))

    @property
    def centres(self) -> list[torch.Tensor]:
        """The per-dimension centre buffers, ``[len(centres[d])]`` each."""
        return [getattr(self, f"centres_{d}") for d in range(self.n_dims)]

    def extra_repr(self) -> str:
        return f"sizes={self.sizes}, n_features={self.n_features}"

    def per_dimension(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Normalised 1-D Gaussian vectors, one per dimension: ``[..., len(centres[d])]`` each."""
        if x.dim() == 0 or x.shape[-1] != self.n_dims:
            raise ValueError(
                f"NormalisedRBF: expected input of shape [..., {self.n_dims}], got {tuple(x.shape)}"
            )
        if not x.is_floating_point():
            x = x.to(self.widths.dtype)
        out = []
        for d, c in enumerate(self.centres):
            c = c.to(x.dtype)
            sigma = self.widths[d].to(x.dtype)
            xd = x[..., d : d + 1]  # [..., 1]
            # Index of the nearest centre = the largest exponent. Clamping to the grid
            # first keeps the nearest centre and avoids rounding ties for huge |x|.
            xc = xd.clamp(min=c[0], max=c[-1])
            nearest = torch.argmin((xc - c).abs(), dim=-1, keepdim=True)  # [..., 1]
            c_star = c[nearest]  # [..., 1]
            # e_k - e_max = ((x - c*)^2 - (x - c_k)^2) / sigma^2
            #             = 2 (c_k - c*) (x - (c_k + c*) / 2) / sigma^2   (<= 0; no inf - inf)
            rel = 2.0 * (c - c_star) * (xd - 0.5 * (c + c_star)) / sigma**2
            g = torch.exp(rel)
            out.append(g / g.sum(dim=-1, keepdim=True))
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Features ``[..., n_features]`` of ``x: [..., D]`` (C order, last dimension fastest)."""
        vecs = self.per_dimension(x)
        out = vecs[0]
        for g in vecs[1:]:
            out = (out.unsqueeze(-1) * g.unsqueeze(-2)).flatten(-2)
        return out
