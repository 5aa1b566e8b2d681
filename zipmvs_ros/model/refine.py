"""Residual depth refinement (identical to PatchmatchNet's): 1/2-resolution depth -> full size."""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from zipmvs_ros.model import onednn_fused
from zipmvs_ros.model.cpu_kernels import CpuKernels, one_input_block, one_output_conv, planar_block_applies, planar_conv
from zipmvs_ros.model.layers import ConvBnReLU


class DepthRefinement(nn.Module):
    """Predicts a residual on the normalised, nearest-upsampled depth from the full-res image."""

    def __init__(self) -> None:
        super().__init__()
        self.image_branch = ConvBnReLU(3, 8)
        self.depth_branch = nn.Sequential(ConvBnReLU(1, 8), ConvBnReLU(8, 8))
        self.depth_up = nn.Sequential(
            nn.ConvTranspose2d(8, 8, 3, stride=2, padding=1, output_padding=1, bias=False),
            nn.BatchNorm2d(8),
            nn.ReLU(inplace=True),
        )
        self.fuse = ConvBnReLU(16, 8)
        self.residual = nn.Conv2d(8, 1, 3, padding=1)

    def forward(
        self,
        image: torch.Tensor,
        depth: torch.Tensor,
        d_min: torch.Tensor,
        d_max: torch.Tensor,
        kernels: CpuKernels | None = None,
    ) -> torch.Tensor:
        """Args:
            image: (B, 3, H, W) reference image in [0, 1].
            depth: (B, 1, h, w) level-1 depth, h = ceil(H / 2).
            d_min, d_max: (B,).
            kernels: the fused CPU kernels (inference only: the 1-, 3- and 8-input convs and the residual conv run there).

        Returns:
            (B, 1, H, W) refined depth.
        """
        h, w = image.shape[2:]
        lo = d_min.view(-1, 1, 1, 1)
        span = (d_max - d_min).view(-1, 1, 1, 1)
        norm = (depth - lo) / span
        # oneDNN's 2D convolutions run markedly faster on channels-last tensors on CPU (the
        # layout then propagates through every conv below; the arithmetic is the same).
        layout = torch.channels_last if image.device.type == "cpu" else torch.contiguous_format
        # The first layer reads a 1-channel map (the one-input kernel where loaded); its 8-channel
        # output comes back channels-last on the CPU.
        branch = one_input_block(kernels, norm, self.depth_branch[0])
        up = self._upsample(self.depth_branch[1](branch))[:, :, :h, :w]
        del branch
        if up.shape[2:] != (h, w):
            up = F.interpolate(up, size=(h, w), mode="nearest")
        # fuse(cat([up, img])) computed as conv(up) + conv(img) with the two weight halves:
        # the same convolution without the 16-channel full-resolution concatenation.
        conv, bn = self.fuse[0], self.fuse[1]
        fused = F.conv2d(up, conv.weight[:, :8], conv.bias, padding=1)
        del up
        if planar_block_applies(kernels, image, self.image_branch) and isinstance(bn, nn.Identity):
            # The image's planes straight into the 3 -> 8 and 8 -> 8 kernels (oneDNN runs 3- and
            # 8-channel layers at half its rate); the second adds the up-branch half and the ReLU.
            branch = self.image_branch[0]
            img = planar_conv(kernels, image, branch.weight, branch.bias, relu=True, channels_last=False)
            fused = planar_conv(kernels, img, conv.weight[:, 8:], None, relu=True, channels_last=True, residual=fused)
            del img
        else:
            # The image's channels-last copy is a temporary: gone before the peak of this sum.
            fused += F.conv2d(self.image_branch(image.contiguous(memory_format=layout)), conv.weight[:, 8:], None, padding=1)
            fused = self.fuse[2](bn(fused))
        # The 8 -> 1 residual conv: the fused kernel where loaded (oneDNN is slow with one output).
        res = one_output_conv(kernels, fused, self.residual)
        norm_up = F.interpolate(norm, scale_factor=2, mode="nearest")[:, :, :h, :w]
        if norm_up.shape[2:] != (h, w):
            norm_up = F.interpolate(norm, size=(h, w), mode="nearest")
        return ((norm_up + res) * span + lo).contiguous()

    def _upsample(self, x: torch.Tensor) -> torch.Tensor:
        """``depth_up`` (transposed conv, BN, ReLU); folded at CPU inference, one oneDNN call."""
        deconv, bn = self.depth_up[0], self.depth_up[1]
        if isinstance(bn, nn.Identity) and onednn_fused.applies(x, self):
            return onednn_fused.conv_transpose(x, deconv, relu=True)
        return self.depth_up(x)
