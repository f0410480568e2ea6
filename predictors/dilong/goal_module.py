"""The goal module: Y-Net's U-Net mapping observed heatmaps and the semantic crop to future heatmaps.

Layout (Y-Net, ``ynet/model.py``): an encoder of conv stages (the first a single 3x3 conv, the
others a 2x2 max-pool then two 3x3 convs, ReLU, no BatchNorm) and a last max-pool; a centre
block of two 3x3 convs; a decoder that per level upsamples x2 bilinearly, applies a 3x3 conv
halving the channels, concatenates the encoder skip and applies two 3x3 convs; a 1x1 conv to the
logits. The Di-Long paper calls its stages "residual blocks" but gives Y-Net's widths and cites
Y-Net; we follow Y-Net's (non-residual) code. Spatial sizes are crop cells; the side must be a
multiple of ``2 ** len(encoder)`` (32 with the default five stages).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

#: Y-Net's widths, as the Di-Long paper states them.
ENCODER_CHANNELS = (32, 32, 64, 64, 64)
DECODER_CHANNELS = (64, 64, 64, 32, 32)
CENTRE_CHANNELS = 128


def _conv(c_in: int, c_out: int) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c_out, kernel_size=3, padding=1), nn.ReLU(inplace=True)]


class UNet(nn.Module):
    """Y-Net's U-Net: (B, in_channels, G, G) -> (B, out_channels, G, G) logits."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        encoder: Sequence[int] = ENCODER_CHANNELS,
        decoder: Sequence[int] = DECODER_CHANNELS,
        centre: int = CENTRE_CHANNELS,
    ):
        super().__init__()
        encoder, decoder = tuple(encoder), tuple(decoder)
        if len(encoder) != len(decoder) or not encoder:
            raise ValueError(f"encoder and decoder need the same (non-zero) depth, got {encoder} / {decoder}")
        if in_channels < 1 or out_channels < 1:
            raise ValueError(f"in/out channels must be positive, got {in_channels} / {out_channels}")
        self.multiple = 2 ** len(encoder)
        stages = [nn.Sequential(*_conv(in_channels, encoder[0]))]
        for c_in, c_out in itertools.pairwise(encoder):
            stages.append(nn.Sequential(nn.MaxPool2d(2), *_conv(c_in, c_out), *_conv(c_out, c_out)))
        self.encoder = nn.ModuleList(stages)
        self.centre = nn.Sequential(nn.MaxPool2d(2), *_conv(encoder[-1], centre), *_conv(centre, centre))
        ups_in = (centre, *decoder[:-1])
        skips = encoder[::-1]
        self.up_convs = nn.ModuleList(nn.Conv2d(c, c // 2, kernel_size=3, padding=1) for c in ups_in)
        self.decoder = nn.ModuleList(
            nn.Sequential(*_conv(c // 2 + s, d), *_conv(d, d))
            for c, s, d in zip(ups_in, skips, decoder, strict=True)
        )
        self.head = nn.Conv2d(decoder[-1], out_channels, kernel_size=1)
        # channels-last (NHWC) runs the small convs of this net ~1.5x faster on a CPU (oneDNN's
        # preferred layout), in training and inference alike; weights are stored that way too
        self.to(memory_format=torch.channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits (B, out_channels, H, W) of an input (B, in_channels, H, W)."""
        h, w = x.shape[-2:]
        if h % self.multiple or w % self.multiple:
            raise ValueError(
                f"UNet input side must be a multiple of {self.multiple} (2 ** {len(self.encoder)} "
                f"pooling levels), got {h}x{w}; pad or choose the crop size accordingly"
            )
        x = x.contiguous(memory_format=torch.channels_last)
        skips = []
        for stage in self.encoder:
            x = stage(x)
            skips.append(x)
        x = self.centre(x)
        for up_conv, block, skip in zip(self.up_convs, self.decoder, reversed(skips), strict=True):
            x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
            x = block(torch.cat([up_conv(x), skip], dim=1))
        return self.head(x)


class GoalModule(nn.Module):
    """G: Cat(U_p, M) -> z, heatmap logits (B, pred_len, G, G) of the future steps.

    ``obs_heatmaps`` (B, obs_len, G, G) are the peak-1 Gaussians of the observed steps (or, in the
    teacher's ``x^TS`` view, partly the student's sigmoid maps); ``semantic`` (B, n_semantic, G, G)
    is the one-hot crop, or None when ``n_semantic`` is 0 (the no-semantic-map ablation).
    ``sigmoid(logits)`` are the per-cell probabilities; the sampling temperature is applied by
    :mod:`predictors.dilong.sampling`, not here.
    """

    def __init__(
        self,
        obs_len: int,
        pred_len: int,
        n_semantic: int = 6,
        encoder: Sequence[int] = ENCODER_CHANNELS,
        decoder: Sequence[int] = DECODER_CHANNELS,
        centre: int = CENTRE_CHANNELS,
    ):
        super().__init__()
        if obs_len < 1 or pred_len < 1 or n_semantic < 0:
            raise ValueError(
                f"need obs_len, pred_len >= 1, n_semantic >= 0; got {obs_len, pred_len, n_semantic}"
            )
        self.obs_len, self.pred_len, self.n_semantic = obs_len, pred_len, n_semantic
        self.unet = UNet(obs_len + n_semantic, pred_len, encoder, decoder, centre)

    def forward(self, obs_heatmaps: torch.Tensor, semantic: torch.Tensor | None = None) -> torch.Tensor:
        """Future heatmap logits (B, pred_len, G, G)."""
        if obs_heatmaps.shape[1] != self.obs_len:
            raise ValueError(f"expected {self.obs_len} observed heatmaps, got {tuple(obs_heatmaps.shape)}")
        if self.n_semantic:
            if semantic is None or semantic.shape[1] != self.n_semantic:
                got = None if semantic is None else tuple(semantic.shape)
                raise ValueError(f"expected a semantic crop with {self.n_semantic} channels, got {got}")
            obs_heatmaps = torch.cat([obs_heatmaps, semantic.to(obs_heatmaps.dtype)], dim=1)
        return self.unet(obs_heatmaps)
