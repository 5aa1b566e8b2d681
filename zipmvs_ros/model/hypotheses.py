"""Depth hypotheses: uniform inverse depth at level 3, Differentiable Depth Range (DDR) below.

All depth tensors are z-depth; ``d_min``/``d_max`` are per batch element, shape (B,).
"""
from __future__ import annotations

import torch
from torch import nn

from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model.cpu_kernels import CpuKernels, one_input_block, one_output_conv
from zipmvs_ros.model.layers import ConvBnReLU


def _bcast(x: torch.Tensor, ndim: int) -> torch.Tensor:
    """(B,) -> (B, 1, ..., 1) with ``ndim`` dims."""
    return x.reshape(-1, *([1] * (ndim - 1)))


def uniform_inverse_hypotheses(
    d_min: torch.Tensor, d_max: torch.Tensor, num: int, hw: tuple[int, int]
) -> torch.Tensor:
    """Level-3 hypotheses: ``num`` depths uniform in inverse depth from d_min to d_max.

    Args:
        d_min, d_max: (B,) depth bounds.
        num: number of hypotheses D.
        hw: (H, W) of the level.

    Returns:
        (B, D, H, W) depths, increasing along D (first = d_min, last = d_max).
    """
    steps = torch.linspace(0.0, 1.0, num, device=d_min.device, dtype=d_min.dtype)
    inv_near = 1.0 / d_min.reshape(-1, 1)
    inv_far = 1.0 / d_max.reshape(-1, 1)
    inv = inv_near + (inv_far - inv_near) * steps  # (B, D)
    return (1.0 / inv)[:, :, None, None].expand(-1, -1, hw[0], hw[1]).contiguous()


def clamp_inverse_to_range(inv: torch.Tensor, d_min: torch.Tensor, d_max: torch.Tensor) -> torch.Tensor:
    """Inverse depths (B, ...) clamped to [1/d_max, 1/d_min]; d_min, d_max: (B,)."""
    return torch.maximum(torch.minimum(inv, _bcast(1.0 / d_min, inv.dim())), _bcast(1.0 / d_max, inv.dim()))


def central_dense_offsets(n: int, device: torch.device | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Central-Densely offsets o_s = sign(x_s) * x_s^2 for x_s = linspace(-1, 1, n). Shape (n,)."""
    x = torch.linspace(-1.0, 1.0, n, device=device, dtype=dtype)
    return torch.sign(x) * x * x


def disparity_gain(rays: torch.Tensor, offset: torch.Tensor, inv_depth: torch.Tensor, stride: float) -> torch.Tensor:
    """How far one source's projection of each reference pixel moves per unit of inverse depth, in
    input pixels: |d q / d rho| at rho = ``inv_depth``, for q(rho) = pi(a + rho b) with a the pixel's
    ray and b the translation term of :func:`cost_volume.make_geometry` (a = K_s R K_r^-1 p,
    b = K_s t, both at the level). Zero where the point would be behind the source.

    Args:
        rays: (B, 3, h*w) a; offset: (B, 3, 1) b; inv_depth: (B, 1, h, w); stride: input pixels per
            level pixel (2^level).

    Returns:
        (B, 1, h, w).
    """
    b, _, h, w = inv_depth.shape
    rho = inv_depth.reshape(b, 1, h * w).to(rays.dtype)
    z = rays[:, 2:3] + rho * offset[:, 2:3]  # (B, 1, HW)
    flow = offset[:, :2] * rays[:, 2:3] - rays[:, :2] * offset[:, 2:3]  # (B, 2, HW)
    gain = flow.norm(dim=1, keepdim=True) / z.clamp_min(1e-6) ** 2 * stride
    return torch.where(z > 1e-6, gain, torch.zeros_like(gain)).reshape(b, 1, h, w).to(inv_depth.dtype)


class ARNet(nn.Module):
    """Adaptive Range Network: confidence (B,1,H,W) -> coefficient map A (B,1,H,W), clamped.

    Three Conv-BN-ReLU blocks and a final conv, channels 1 -> 8 -> 16 -> 8 -> 1, kernel 3.
    """

    def __init__(self, zeta_min: float = 0.5, zeta_max: float = 5.0) -> None:
        super().__init__()
        self.zeta_min = zeta_min
        self.zeta_max = zeta_max
        self.body = nn.Sequential(ConvBnReLU(1, 8), ConvBnReLU(8, 16), ConvBnReLU(16, 8))
        self.head = nn.Conv2d(8, 1, 3, padding=1)
        # Start near A = 1 (the interval theta * range) so training begins from the paper's prior.
        nn.init.zeros_(self.head.weight)
        nn.init.constant_(self.head.bias, 1.0)

    def forward(self, confidence: torch.Tensor, kernels: CpuKernels | None = None) -> torch.Tensor:
        """Args: confidence (B, 1, H, W); kernels: the fused CPU kernels (inference only).
        Returns A (B, 1, H, W)."""
        if confidence.device.type != "cpu" or torch.is_grad_enabled():
            return self.head(self.body(confidence)).clamp(self.zeta_min, self.zeta_max)
        # CPU inference: the 8- and 16-channel convs are faster channels-last; the first layer
        # (one input channel) writes that layout (the one-input kernel where loaded).
        x = one_input_block(kernels, confidence, self.body[0])
        x = self.body[2](self.body[1](x))
        return one_output_conv(kernels, x, self.head).contiguous().clamp(self.zeta_min, self.zeta_max)


class DifferentiableDepthRange(nn.Module):
    """DDR for one level: n CD-spaced hypotheses around the upsampled previous depth.

    inverse d_s = 1 / U(D_{l+1}) + theta_l * (1/d_min - 1/d_max) * A_l * o_s, clamped to the
    inverse range so every hypothesis lies in [d_min, d_max].

    With ``spacing="fixed"`` (the ablation) the offsets are uniform in [-1, 1], A_l = 1 and theta
    stays at its initial value: a fixed-width band around the previous depth.

    With ``interval_cap`` c > 0 the bracket term (1/d_min - 1/d_max) is, per image, at most c times
    the mean inverse depth of the centre; with ``interval_cap_px`` p > 0, per pixel, at most the
    inverse-depth step that moves the pixel's projection p input pixels in its most sensitive
    source view (:meth:`bracket_unit`).
    """

    def __init__(self, num: int, theta_init: float, zeta_min: float, zeta_max: float, spacing: str = "adaptive",
                 interval_cap: float = 0.0, interval_cap_px: float = 0.0) -> None:
        super().__init__()
        self.num = num
        self.spacing = spacing
        self.interval_cap = float(interval_cap)
        self.interval_cap_px = float(interval_cap_px)
        self.theta = nn.Parameter(torch.tensor(float(theta_init)))
        self.theta_init = float(theta_init)
        self.arnet = ARNet(zeta_min, zeta_max)
        offsets = central_dense_offsets(num) if spacing == "adaptive" else torch.linspace(-1.0, 1.0, num)
        self.register_buffer("offsets", offsets, persistent=False)

    def forward(
        self,
        depth_up: torch.Tensor,
        confidence_up: torch.Tensor,
        d_min: torch.Tensor,
        d_max: torch.Tensor,
        kernels: CpuKernels | None = None,
        gain: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Args:
            depth_up: (B, 1, H, W) previous-level depth, bilinearly upsampled to this level.
            confidence_up: (B, 1, H, W) previous-level confidence, upsampled.
            d_min, d_max: (B,).
            kernels: the fused CPU kernels (inference only; ARNet's head runs there).
            gain: (B, 1, H, W) :func:`disparity_gain` at the centre, largest over the sources
                (needed by ``interval_cap_px``).

        Returns:
            hypotheses (B, n, H, W) depths, and the coefficient map A (B, 1, H, W).
        """
        if self.spacing == "adaptive":
            coeff, theta = self.arnet(confidence_up, kernels), self.theta
        else:
            coeff, theta = torch.ones_like(confidence_up), torch.tensor(self.theta_init, dtype=depth_up.dtype)
        inv_center = 1.0 / depth_up.clamp_min(1e-6)
        offsets = self.offsets.to(depth_up.dtype).reshape(1, -1, 1, 1)
        inv = inv_center + theta * self.bracket_unit(inv_center, d_min, d_max, gain) * coeff * offsets
        return 1.0 / clamp_inverse_to_range(inv, d_min, d_max), coeff

    def bracket_unit(self, inv_center: torch.Tensor, d_min: torch.Tensor, d_max: torch.Tensor,
                     gain: torch.Tensor | None = None) -> torch.Tensor:
        """The inverse-depth span the interval scale theta multiplies: 1/d_min - 1/d_max, capped
        per image at ``interval_cap`` times the mean of ``inv_center`` and per pixel at
        ``interval_cap_px`` / ``gain`` when those caps are on (no cap where the gain is 0).

        Args:
            inv_center: (B, 1, H, W) inverse depth of the centre; d_min, d_max: (B,);
            gain: (B, 1, H, W) input pixels per unit inverse depth (:func:`disparity_gain`).

        Returns:
            (B, 1, 1, 1), or (B, 1, H, W) with the pixel cap.

        Raises:
            ConfigError: the pixel cap is on and no gain is given.
        """
        span = (_bcast(1.0 / d_min, 4) - _bcast(1.0 / d_max, 4)).to(inv_center.dtype)
        if self.interval_cap > 0:
            span = torch.minimum(span, self.interval_cap * inv_center.detach().mean(dim=(1, 2, 3), keepdim=True))
        if self.interval_cap_px > 0:
            if gain is None:
                raise ConfigError("interval_cap_px needs the disparity gain of the sources")
            g = gain.detach()
            per_pixel = torch.where(g > 0, self.interval_cap_px / g.clamp_min(1e-12), torch.full_like(g, float("inf")))
            span = torch.minimum(span, per_pixel)
        return span

    def offsets_of(
        self, hypotheses: torch.Tensor, depth_up: torch.Tensor, d_min: torch.Tensor, d_max: torch.Tensor,
        gain: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Each hypothesis's inverse-depth offset from the centre in units of the base interval.

        (1/d_j - 1/U(D_{l+1})) / (|theta_l| :meth:`bracket_unit`): A_l * o_s for the DDR
        hypotheses, the speculated depth's own offset for GDS's. The scale is not differentiated
        (it only normalises an input); values are clamped to +-2 zeta_max.

        Args:
            hypotheses: (B, D, H, W) depths; depth_up: (B, 1, H, W) the centre; d_min, d_max: (B,);
            gain: as for :meth:`forward`.

        Returns:
            (B, 1, D, H, W) offsets, a channel to concatenate to the cost volume.
        """
        theta = self.theta.detach().abs() if self.spacing == "adaptive" else torch.tensor(self.theta_init)
        inv_center = 1.0 / depth_up.clamp_min(1e-6)
        unit = theta.to(hypotheses.dtype).clamp_min(1e-6) * self.bracket_unit(inv_center, d_min, d_max, gain)
        offset = (1.0 / hypotheses - inv_center) / unit
        bound = 2.0 * self.arnet.zeta_max
        return offset.clamp(-bound, bound).unsqueeze(1)
