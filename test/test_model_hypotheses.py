"""DDR / CD offsets / ARNet clamp / coarse hypotheses / confidence definition."""
from __future__ import annotations

import torch

from zipmvs_ros.model.hypotheses import (
    ARNet,
    DifferentiableDepthRange,
    central_dense_offsets,
    uniform_inverse_hypotheses,
)
from zipmvs_ros.model.regression import hypothesis_confidence, regress_depth


def test_cd_offsets_exact() -> None:
    offsets = central_dense_offsets(4, dtype=torch.float64)
    expected = torch.tensor([-1.0, -1.0 / 9.0, 1.0 / 9.0, 1.0], dtype=torch.float64)
    assert torch.allclose(offsets, expected, atol=1e-15)


def test_uniform_inverse_hypotheses_are_uniform_in_inverse_depth() -> None:
    d_min = torch.tensor([0.5, 2.0])
    d_max = torch.tensor([4.0, 10.0])
    hyp = uniform_inverse_hypotheses(d_min, d_max, 48, (3, 5))
    assert hyp.shape == (2, 48, 3, 5)
    inv = 1.0 / hyp[:, :, 0, 0]
    steps = inv[:, 1:] - inv[:, :-1]
    assert torch.allclose(steps, steps[:, :1].expand_as(steps), rtol=1e-4)
    assert torch.allclose(hyp[:, 0, 0, 0], d_min) and torch.allclose(hyp[:, -1, 0, 0], d_max)


def test_arnet_output_clamped() -> None:
    net = ARNet(0.5, 5.0)
    with torch.no_grad():
        net.head.bias.fill_(100.0)
        assert (net(torch.rand(1, 1, 8, 8)) == 5.0).all()
        net.head.bias.fill_(-100.0)
        assert (net(torch.rand(1, 1, 8, 8)) == 0.5).all()


def test_ddr_formula_and_bounds() -> None:
    ddr = DifferentiableDepthRange(4, theta_init=0.05, zeta_min=0.5, zeta_max=5.0).eval()
    d_min, d_max = torch.tensor([1.0]), torch.tensor([10.0])
    depth = torch.full((1, 1, 4, 4), 3.0)
    conf = torch.rand(1, 1, 4, 4)
    with torch.no_grad():
        hyp, coeff = ddr(depth, conf, d_min, d_max)
    assert hyp.shape == (1, 4, 4, 4)
    assert ((coeff >= 0.5) & (coeff <= 5.0)).all()
    offsets = central_dense_offsets(4).view(1, 4, 1, 1)
    expect_inv = 1.0 / 3.0 + 0.05 * (1.0 - 0.1) * coeff * offsets
    assert torch.allclose(1.0 / hyp, expect_inv, rtol=1e-5)
    # A depth at the edge of the range with a huge interval still stays inside [d_min, d_max].
    with torch.no_grad():
        ddr.theta.fill_(10.0)
        hyp, _ = ddr(torch.full((1, 1, 4, 4), 1.01), conf, d_min, d_max)
    assert (hyp >= 1.0 - 1e-5).all() and (hyp <= 10.0 + 1e-4).all()


def test_confidence_sums_three_nearest_hypotheses() -> None:
    # Unevenly spaced hypotheses: 1.0, 1.1, 2.0, 4.0, 8.0 with a hand-built probability.
    hyp = torch.tensor([1.0, 1.1, 2.0, 4.0, 8.0]).view(1, 5, 1, 1)
    prob = torch.tensor([0.1, 0.2, 0.3, 0.3, 0.1]).view(1, 5, 1, 1)
    depth = regress_depth(prob, hyp)
    assert torch.allclose(depth, torch.tensor(0.1 + 0.22 + 0.6 + 1.2 + 0.8).view(1, 1, 1, 1))
    # depth = 2.92: nearest by distance are 2.0 (0.92), 4.0 (1.08), 1.1 (1.82) -> 0.3 + 0.3 + 0.2.
    conf = hypothesis_confidence(prob, hyp, depth, neighbours=3)
    assert torch.allclose(conf, torch.tensor(0.8).view(1, 1, 1, 1))
    # By index neighbours it would be 0.2 + 0.3 + 0.3 as well, so check a case where they differ.
    depth2 = torch.tensor(1.05).view(1, 1, 1, 1)
    conf2 = hypothesis_confidence(prob, hyp, depth2, neighbours=3)
    assert torch.allclose(conf2, torch.tensor(0.1 + 0.2 + 0.3).view(1, 1, 1, 1))


def test_fixed_spacing_is_a_uniform_band_independent_of_confidence() -> None:
    """The ablation's DDR: uniform inverse-depth offsets at the initial theta, no ARNet."""
    from zipmvs_ros.model.hypotheses import DifferentiableDepthRange

    ddr = DifferentiableDepthRange(4, 0.05, 0.5, 5.0, spacing="fixed")
    depth = torch.full((1, 1, 3, 4), 2.0)
    d_min, d_max = torch.tensor([1.0]), torch.tensor([10.0])
    hyp_lo, coeff = ddr(depth, torch.zeros_like(depth), d_min, d_max)
    hyp_hi, _ = ddr(depth, torch.ones_like(depth), d_min, d_max)
    assert torch.equal(hyp_lo, hyp_hi) and torch.equal(coeff, torch.ones_like(coeff))
    inv = 1.0 / hyp_lo[0, :, 0, 0]
    step = 0.05 * (1.0 - 0.1) * 2.0 / 3.0  # theta * (1/d_min - 1/d_max) * (2 / (n - 1))
    assert torch.allclose(inv[:-1] - inv[1:], torch.full((3,), -step), atol=1e-6)


def test_hypothesis_offsets_are_the_ddr_coefficients_times_the_cd_offsets() -> None:
    torch.manual_seed(0)
    ddr = DifferentiableDepthRange(4, 0.05, 0.5, 5.0).eval()
    depth_up = torch.full((1, 1, 6, 7), 3.0) + torch.rand(1, 1, 6, 7)
    conf = torch.rand(1, 1, 6, 7)
    d_min, d_max = torch.tensor([1.0]), torch.tensor([20.0])
    with torch.no_grad():
        hyp, coeff = ddr(depth_up, conf, d_min, d_max)
        offsets = ddr.offsets_of(hyp, depth_up, d_min, d_max)
    assert offsets.shape == (1, 1, 4, 6, 7)
    expected = coeff * ddr.offsets.reshape(1, -1, 1, 1)  # A_l * o_s, in units of theta (1/d_min - 1/d_max)
    assert torch.allclose(offsets[:, 0], expected, atol=1e-4)
    # A hypothesis far outside the interval is clamped to +-2 zeta_max.
    far = ddr.offsets_of(torch.full((1, 1, 6, 7), 19.9), torch.full((1, 1, 6, 7), 1.01), d_min, d_max)
    assert torch.all(far == -10.0)


def test_interval_cap_limits_a_loose_bracket_per_image_and_leaves_a_tight_one() -> None:
    torch.manual_seed(0)
    paper = DifferentiableDepthRange(4, 0.05, 0.5, 5.0).eval()
    capped = DifferentiableDepthRange(4, 0.05, 0.5, 5.0, interval_cap=1.0).eval()
    capped.load_state_dict(paper.state_dict())
    # Image 0: a loose bracket (1/1 - 1/20 = 0.95 against a mean inverse centre of ~0.29);
    # image 1: a tight one (1/2.5 - 1/4 = 0.15 < 1.0 x ~0.29): only image 0 is capped.
    depth_up = torch.cat([torch.full((1, 1, 5, 6), 3.0), torch.full((1, 1, 5, 6), 3.0)]) + 0.5 * torch.rand(2, 1, 5, 6)
    conf = torch.rand(2, 1, 5, 6)
    d_min, d_max = torch.tensor([1.0, 2.5]), torch.tensor([20.0, 4.0])
    with torch.no_grad():
        hyp_paper, coeff = paper(depth_up, conf, d_min, d_max)
        hyp_capped, coeff_capped = capped(depth_up, conf, d_min, d_max)
        offsets = capped.offsets_of(hyp_capped, depth_up, d_min, d_max)
    assert torch.equal(coeff, coeff_capped)
    assert torch.equal(hyp_paper[1], hyp_capped[1])  # tight bracket: the paper's unit
    inv_c = 1.0 / depth_up[0]
    unit = float(inv_c.mean())  # cap 1.0 x the mean inverse centre depth
    expect = inv_c + 0.05 * unit * coeff[0] * capped.offsets.reshape(-1, 1, 1)
    assert torch.allclose(1.0 / hyp_capped[0], expect, rtol=1e-5)
    assert not torch.allclose(hyp_paper[0], hyp_capped[0])
    # The regulariser's offset channel is in the same (capped) unit: A_l * o_s again.
    assert torch.allclose(offsets[:, 0], coeff_capped * capped.offsets.reshape(1, -1, 1, 1), atol=1e-4)
    # A cap above every bracket changes nothing.
    loose = DifferentiableDepthRange(4, 0.05, 0.5, 5.0, interval_cap=100.0).eval()
    loose.load_state_dict(paper.state_dict())
    with torch.no_grad():
        assert torch.equal(loose(depth_up, conf, d_min, d_max)[0], hyp_paper)


def test_interval_cap_is_validated() -> None:
    import pytest

    from zipmvs_ros.errors import ConfigError
    from zipmvs_ros.model.config import ZipMVSConfig

    assert ZipMVSConfig(interval_cap=1.25).interval_cap == 1.25
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="interval_cap"):
            ZipMVSConfig(interval_cap=bad)


def test_disparity_gain_of_a_rectified_pair_is_focal_times_baseline() -> None:
    from zipmvs_ros.model.cost_volume import level_intrinsics, make_geometry
    from zipmvs_ros.model.hypotheses import disparity_gain

    f, baseline = 300.0, 0.2
    K = torch.tensor([[f, 0.0, 79.5], [0.0, f, 63.5], [0.0, 0.0, 1.0]])
    src_T_ref = torch.eye(4)
    src_T_ref[0, 3] = -baseline  # the source sits 0.2 m to the right: disparity f B / z pixels
    for level, (h, w) in ((1, (64, 80)), (2, (32, 40))):
        K_l = level_intrinsics(K, level)[None]
        geom = make_geometry(K_l, K_l, src_T_ref[None], (h, w), (h, w))
        inv = torch.rand(1, 1, h, w) * 0.5 + 0.2
        gain = disparity_gain(geom.rays, geom.offset, inv, float(2**level))
        assert torch.allclose(gain, torch.full_like(gain, f * baseline), rtol=1e-4)  # input pixels per 1/m
    # A point behind the source has no gain (no cap there).
    behind = disparity_gain(torch.tensor([[[0.0], [0.0], [1.0]]]), torch.tensor([[[0.0], [0.0], [-2.0]]]),
                            torch.ones(1, 1, 1, 1), 2.0)
    assert float(behind) == 0.0


def test_interval_cap_px_limits_the_bracket_to_that_many_pixels_of_disparity() -> None:
    import pytest

    from zipmvs_ros.errors import ConfigError

    torch.manual_seed(0)
    paper = DifferentiableDepthRange(4, 0.05, 0.5, 5.0).eval()
    capped = DifferentiableDepthRange(4, 0.05, 0.5, 5.0, interval_cap_px=30.0).eval()
    capped.load_state_dict(paper.state_dict())
    depth_up = torch.full((1, 1, 5, 6), 3.0)
    conf = torch.rand(1, 1, 5, 6)
    d_min, d_max = torch.tensor([1.0]), torch.tensor([20.0])  # span 0.95 / m
    gain = torch.full((1, 1, 5, 6), 60.0)  # 60 px per 1/m: the bracket spans 57 px, capped at 30
    gain[..., 0] = 10.0  # 9.5 px: under the cap
    gain[..., 1] = 0.0  # no parallax: no cap
    with torch.no_grad():
        hyp_paper, coeff = paper(depth_up, conf, d_min, d_max)
        hyp, _ = capped(depth_up, conf, d_min, d_max, gain=gain)
    unit = torch.minimum(torch.tensor(0.95), 30.0 / gain.clamp_min(1e-12))
    unit[..., 1] = 0.95
    expect = 1.0 / 3.0 + 0.05 * unit * coeff * capped.offsets.reshape(1, -1, 1, 1)
    assert torch.allclose(1.0 / hyp, expect, rtol=1e-5)
    assert torch.equal(hyp[..., :2], hyp_paper[..., :2])
    with pytest.raises(ConfigError, match="disparity gain"):
        capped(depth_up, conf, d_min, d_max)
