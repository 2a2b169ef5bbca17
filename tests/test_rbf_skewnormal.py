"""Tests for the normalised RBF features (docs/spec.md §A3) and the skew-normal distribution (docs/spec.md §A4)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats

from torchsub.policies.rbf import (
    PAPER_ACTION_CENTRES_DEG,
    PAPER_STATE_CENTRES,
    NormalisedRBF,
    default_widths,
    paper_action_centres_rad,
)
from torchsub.policies.skewnormal import SkewNormal

torch.set_num_threads(1)


# --------------------------------------------------------------------------- RBF
def _brute_force(rbf: NormalisedRBF, x: torch.Tensor) -> torch.Tensor:
    """Direct (non-separable) evaluation of psi on the full grid, float64, C order."""
    grids = torch.meshgrid(*[c.double() for c in rbf.centres], indexing="ij")
    c = torch.stack([g.reshape(-1) for g in grids], dim=-1)  # [n_features, D], C order
    e = -(((x.double().unsqueeze(-2) - c) / rbf.widths.double()) ** 2).sum(-1)
    return torch.softmax(e, dim=-1)


def test_paper_grid_shape_and_constants() -> None:
    rbf = NormalisedRBF(PAPER_STATE_CENTRES)
    assert rbf.n_features == 7 * 6 * 7 * 6 == 1764
    assert [len(c) for c in rbf.centres] == [7, 6, 7, 6]
    out = rbf(torch.zeros(3, 5, 4))
    assert out.shape == (3, 5, 1764)
    assert len(PAPER_ACTION_CENTRES_DEG) == 12
    assert paper_action_centres_rad() == pytest.approx([math.radians(a) for a in PAPER_ACTION_CENTRES_DEG])
    assert paper_action_centres_rad()[0] == pytest.approx(-math.pi / 2)
    # the action grid's default width is 9 degrees (docs/spec.md §A3)
    assert default_widths([PAPER_ACTION_CENTRES_DEG]) == pytest.approx([9.0])


def test_paper_default_widths() -> None:
    # Gaps computed independently from the printed grids.
    expected = [0.5 * float(np.max(np.diff(np.asarray(c)))) for c in PAPER_STATE_CENTRES]
    # x1, x2 gaps 0.2, 0.4, ...: 0.2; y1 largest gap 0.75: 0.375; u printed centres
    # give gaps 0.094, 0.187, 0.188, 0.187, 0.094 -> largest 0.188 -> 0.094 (not 0.09375).
    assert expected == pytest.approx([0.2, 0.375, 0.2, 0.094], abs=1e-12)
    rbf = NormalisedRBF(PAPER_STATE_CENTRES)
    assert rbf.widths.tolist() == pytest.approx([0.2, 0.375, 0.2, 0.094], rel=1e-6)


def test_features_sum_to_one_random_and_far() -> None:
    rbf = NormalisedRBF(PAPER_STATE_CENTRES)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(500, 4, generator=g) * 4.0 - 2.0
    out = rbf(x)
    assert torch.all(out >= 0)
    assert torch.allclose(out.sum(-1), torch.ones(500), atol=1e-5)
    # far outside the grid: 100 m (and much further) in every direction
    far = torch.tensor(
        [[100.0, 100.0, 100.0, 100.0], [-100.0, -100.0, -100.0, -100.0], [100.0, -100.0, 0.0, 0.3], [1e30, -1e30, 1e20, -3e38]]
    )
    out = rbf(far)
    assert torch.isfinite(out).all()
    assert torch.allclose(out.sum(-1), torch.ones(4), atol=1e-5)
    # far away the features become one-hot on the nearest grid corner
    assert out[0].argmax().item() == rbf.n_features - 1
    assert out[1].argmax().item() == 0
    assert out[0].max().item() == pytest.approx(1.0)


def test_matches_brute_force() -> None:
    rbf = NormalisedRBF(PAPER_STATE_CENTRES)
    g = torch.Generator().manual_seed(1)
    x = (torch.rand(64, 4, generator=g, dtype=torch.float64) * 3.0 - 1.5)
    fast = rbf.double()(x)
    assert fast.dtype == torch.float64
    assert torch.allclose(fast, _brute_force(rbf, x), atol=1e-12)


def test_on_centre_maximum_and_c_order() -> None:
    rbf = NormalisedRBF(PAPER_STATE_CENTRES)
    sizes = [len(c) for c in PAPER_STATE_CENTRES]
    for k in [(0, 0, 0, 0), (3, 2, 5, 1), (6, 5, 6, 5), (1, 4, 0, 3), (2, 0, 6, 4)]:
        x = torch.tensor([PAPER_STATE_CENTRES[d][k[d]] for d in range(4)])
        idx = ((k[0] * sizes[1] + k[1]) * sizes[2] + k[2]) * sizes[3] + k[3]
        assert idx == int(np.ravel_multi_index(k, sizes))
        assert rbf(x).argmax().item() == idx


def test_asymmetric_grid_index_mapping() -> None:
    # two dims with different sizes: the last dimension must be fastest
    rbf = NormalisedRBF([[0.0, 10.0], [0.0, 10.0, 20.0]], widths=[1.0, 1.0])
    out = rbf(torch.tensor([[0.0, 20.0], [10.0, 0.0], [10.0, 10.0]]))
    assert out.argmax(-1).tolist() == [2, 3, 4]
    assert out.max(-1).values.tolist() == pytest.approx([1.0, 1.0, 1.0])


def test_gradients_finite() -> None:
    rbf = NormalisedRBF(PAPER_STATE_CENTRES)
    x = torch.tensor([[0.1, 1.0, -0.3, 0.2], [50.0, -50.0, 50.0, 50.0]], requires_grad=True)
    (rbf(x) * torch.arange(1764.0)).sum().backward()
    assert torch.isfinite(x.grad).all()


@pytest.mark.parametrize(
    "centres, widths, match",
    [
        ([], None, "at least one dimension"),
        ([[0.0, 1.0], []], None, "empty"),
        ([[0.0, 1.0, 1.0]], None, "strictly increasing"),
        ([[1.0, 0.0]], None, "strictly increasing"),
        ([[0.0, float("nan")]], None, "finite"),
        ([[0.0, 1.0]], [0.0], "positive"),
        ([[0.0, 1.0]], [-1.0], "positive"),
        ([[0.0, 1.0], [0.0, 2.0]], [1.0], "widths"),
        ([[0.0]], None, "single centre"),
    ],
)
def test_bad_constructor_args(centres: list, widths: list | None, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        NormalisedRBF(centres, widths)


def test_bad_input_dimension() -> None:
    rbf = NormalisedRBF(PAPER_STATE_CENTRES)
    with pytest.raises(ValueError, match=r"\[\.\.\., 4\]"):
        rbf(torch.zeros(10, 3))
    with pytest.raises(ValueError):
        rbf(torch.tensor(0.0))


# --------------------------------------------------------------------- SkewNormal
PARAMS = [(0.0, 1.0, 0.0), (0.5, 2.0, 1.0), (-1.0, 0.5, -1.0), (0.3, 1.5, 5.0), (2.0, 0.7, -5.0), (0.0, 0.1, 20.0)]


@pytest.mark.parametrize("loc, scale, skew", PARAMS)
def test_log_prob_matches_scipy(loc: float, scale: float, skew: float) -> None:
    x = np.linspace(loc - 8 * scale, loc + 8 * scale, 401)
    d = SkewNormal(torch.tensor(loc, dtype=torch.float64), torch.tensor(scale, dtype=torch.float64), skew)
    got = d.log_prob(torch.tensor(x)).numpy()
    ref = stats.skewnorm.logpdf(x, skew, loc=loc, scale=scale)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    # float32 as well
    d32 = SkewNormal(torch.tensor(loc), torch.tensor(scale), torch.tensor(skew))
    np.testing.assert_allclose(d32.log_prob(torch.tensor(x, dtype=torch.float32)).numpy(), ref, rtol=1e-5, atol=1e-4)


def test_log_prob_batched_parameters() -> None:
    loc = torch.tensor([0.0, 0.5, -1.0, 0.3, 2.0], dtype=torch.float64)
    scale = torch.tensor([1.0, 2.0, 0.5, 1.5, 0.7], dtype=torch.float64)
    skew = torch.tensor([[0.0], [1.0], [-1.0], [5.0], [-5.0]], dtype=torch.float64)  # broadcast to [5, 5]
    d = SkewNormal(loc, scale, skew)
    assert d.batch_shape == (5, 5)
    x = torch.linspace(-4, 4, 81, dtype=torch.float64).reshape(81, 1, 1)
    got = d.log_prob(x)
    assert got.shape == (81, 5, 5)
    ref = stats.skewnorm.logpdf(x.numpy(), skew.numpy(), loc=loc.numpy(), scale=scale.numpy())
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-5, atol=1e-5)
    # expand keeps values
    e = SkewNormal(loc[1], scale[1], skew[3, 0]).expand((3, 2))
    assert e.batch_shape == (3, 2)
    np.testing.assert_allclose(
        e.log_prob(torch.tensor(0.2, dtype=torch.float64)).numpy(),
        np.full((3, 2), stats.skewnorm.logpdf(0.2, 5.0, loc=0.5, scale=2.0)),
        rtol=1e-10,
    )
    assert e.sample_with(torch.Generator().manual_seed(0), (4,)).shape == (4, 3, 2)


def test_skew_zero_is_normal() -> None:
    loc = torch.tensor([0.0, 1.0, -2.0])
    scale = torch.tensor([1.0, 0.3, 2.5])
    x = torch.linspace(-6, 6, 121).unsqueeze(-1)
    got = SkewNormal(loc, scale, 0.0).log_prob(x)
    ref = torch.distributions.Normal(loc, scale).log_prob(x)
    assert torch.allclose(got, ref, atol=1e-6)


@pytest.mark.parametrize("loc, scale, skew", PARAMS)
def test_cdf_matches_scipy(loc: float, scale: float, skew: float) -> None:
    x = np.linspace(loc - 10 * scale, loc + 10 * scale, 301)
    d = SkewNormal(torch.tensor(loc, dtype=torch.float64), torch.tensor(scale, dtype=torch.float64), skew)
    np.testing.assert_allclose(d.cdf(torch.tensor(x)).numpy(), stats.skewnorm.cdf(x, skew, loc=loc, scale=scale), atol=1e-6)


def test_mean_variance_formulas_and_samples() -> None:
    loc = torch.tensor([p[0] for p in PARAMS], dtype=torch.float64)
    scale = torch.tensor([p[1] for p in PARAMS], dtype=torch.float64)
    skew = torch.tensor([p[2] for p in PARAMS], dtype=torch.float64)
    d = SkewNormal(loc, scale, skew)
    n = 200_000
    s = d.sample_with(torch.Generator().manual_seed(123), (n,)).numpy()
    assert s.shape == (n, len(PARAMS))
    for i, (lo, sc, sk) in enumerate(PARAMS):
        m, v, _, k = stats.skewnorm.stats(sk, loc=lo, scale=sc, moments="mvsk")
        assert d.mean[i].item() == pytest.approx(float(m), rel=1e-10, abs=1e-12)
        assert d.variance[i].item() == pytest.approx(float(v), rel=1e-10)
        se_mean = math.sqrt(v / n)
        se_var = math.sqrt((float(k) + 2.0) * v**2 / n)  # var of the sample variance: (mu4 - sigma^4)/n
        assert abs(s[:, i].mean() - m) < 3 * se_mean, (i, s[:, i].mean(), m)
        assert abs(s[:, i].var() - v) < 3 * se_var, (i, s[:, i].var(), v)


@pytest.mark.parametrize("loc, scale, skew", PARAMS)
def test_ks_against_scipy(loc: float, scale: float, skew: float) -> None:
    d = SkewNormal(torch.tensor(loc, dtype=torch.float64), torch.tensor(scale, dtype=torch.float64), skew)
    s = d.sample_with(torch.Generator().manual_seed(7), (20_000,)).numpy()
    p = stats.kstest(s, stats.skewnorm(skew, loc=loc, scale=scale).cdf).pvalue
    assert p > 1e-3


def test_ks_detects_wrong_sign() -> None:
    # the test above can fail: samples of skew +5 are rejected against skew -5
    s = SkewNormal(0.0, 1.0, 5.0).sample_with(torch.Generator().manual_seed(7), (20_000,)).numpy()
    assert stats.kstest(s, stats.skewnorm(-5.0).cdf).pvalue < 1e-3


def test_sample_with_reproducible_and_rsample_grad() -> None:
    d = SkewNormal(torch.zeros(3), torch.ones(3), torch.tensor([-2.0, 0.0, 2.0]))
    a = d.sample_with(torch.Generator().manual_seed(42), (1000,))
    b = d.sample_with(torch.Generator().manual_seed(42), (1000,))
    c = d.sample_with(torch.Generator().manual_seed(43), (1000,))
    assert a.shape == (1000, 3)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert d.sample().shape == (3,)
    assert SkewNormal(0.0, 1.0, 1.0).sample((5, 2)).shape == (5, 2)

    loc = torch.tensor(0.5, requires_grad=True)
    scale = torch.tensor(2.0, requires_grad=True)
    skew = torch.tensor(3.0, requires_grad=True)
    x = SkewNormal(loc, scale, skew).rsample((100,))
    x.sum().backward()
    assert loc.grad.item() == pytest.approx(100.0)
    assert torch.isfinite(scale.grad) and torch.isfinite(skew.grad)
    assert SkewNormal.has_rsample


def test_argument_validation() -> None:
    with pytest.raises(ValueError):
        SkewNormal(0.0, -1.0, 0.0, validate_args=True)
    with pytest.raises(ValueError):
        SkewNormal(0.0, 1.0, float("nan"), validate_args=True)
    with pytest.raises(NotImplementedError):
        SkewNormal(0.0, 1.0, 1.0).icdf(torch.tensor(0.5))
