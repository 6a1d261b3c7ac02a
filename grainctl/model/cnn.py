"""A small convolutional dynamics model for the onboard CPU.

Stride-2 convolution stages (conv -> batch norm -> GELU) take the 128x128 input down
to 8x8. Coordinate channels tell the filters where they are; a position channel draws
the current obstacle centre as a Gaussian blob, so that image features can be read
relative to it. The action image joins either at the input (``action_stage = 0``, as in
the paper) or, average-pooled and still spatially aligned, before stage
``action_stage``: everything before it depends only on the observation and runs once
per obstacle in a decision (:meth:`CNNDynamics.decide`). The readout is the global
average of the last feature map, optionally with the features read at the obstacle
and at the action (``readout = "roi"``); the regression head also sees the current
position (displacement formulation) and the action vector (vector ablation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from grainctl.model.common import (
    RegressionHead,
    check_common,
    check_levels,
    head_extras,
    monotone_levels,
    n_extra_inputs,
    per_candidate,
    to_position,
)


@dataclass(frozen=True)
class CNNConfig:
    image_size: int = 128
    in_channels: int = 7
    # Average-pool the input by this factor first (1: full resolution).
    pool: int = 1
    channels: tuple[int, ...] = (32, 64, 96, 128)
    # Convolutions per stage after the strided one.
    convs_per_stage: int = 0
    coord_channels: bool = True
    # Draw the current position as a Gaussian channel (needs target = "displacement").
    pos_channel: bool = True
    # Gaussian radius in model pixels; position cm -> model pixel: px = cm * scale + offset
    # per axis (release: the measured label -> depth-view map, see Preprocessing).
    pos_sigma_px: float = 6.0
    px_per_cm: tuple[float, float] = (2.845, 3.238)
    px_offset: tuple[float, float] = (17.2, 0.2)
    # Stage before which the action image joins (0: with the input, as in the paper).
    action_stage: int = 0
    # Also join the action's (x, y) at the head when the action comes as an image.
    action_scalars: bool = False
    # "mean": global average of the last feature map; "roi": that plus the features read
    # (bilinearly) at the obstacle's and at the action's position.
    readout: str = "mean"
    head_hidden: int = 128
    dropout: float = 0.2
    action_input: str = "image"
    target: str = "displacement"
    pos_scale_cm: float = 40.0
    out_scale_cm: float = 4.0
    # quantile levels of the outcome per axis (empty: the median only, by L1); the model's
    # point prediction is the 0.5 level
    quantiles: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        check_common(self, self.in_channels)
        check_levels(self.quantiles)
        if not self.channels or any(c <= 0 for c in self.channels):
            raise ValueError("channels must be a non-empty tuple of positive ints")
        if self.pool <= 0 or self.image_size % self.pool:
            raise ValueError("pool must be > 0 and divide image_size")
        if (self.image_size // self.pool) % (2 ** len(self.channels)):
            raise ValueError("image_size / pool must be divisible by 2 ** len(channels)")
        if self.convs_per_stage < 0:
            raise ValueError("convs_per_stage must be >= 0")
        needs_pos = [n for n in ("pos_channel",) if getattr(self, n)]
        if self.readout == "roi":
            needs_pos.append("readout 'roi'")
        if needs_pos and self.target != "displacement":
            raise ValueError(f"{needs_pos[0]} needs target 'displacement' (the position as input)")
        if self.readout not in ("mean", "roi"):
            raise ValueError("readout must be 'mean' or 'roi'")
        if not 0 <= self.action_stage < len(self.channels):
            raise ValueError("action_stage must be in 0..len(channels)-1")
        if self.pos_sigma_px <= 0:
            raise ValueError("pos_sigma_px must be > 0")
        if len(self.px_per_cm) != 2 or min(self.px_per_cm) <= 0:
            raise ValueError("px_per_cm must be two values > 0")
        if len(self.px_offset) != 2:
            raise ValueError("px_offset must be two values")
        if self.head_hidden <= 0:
            raise ValueError("head_hidden must be > 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError("dropout must be in [0, 1)")

    @property
    def arch(self) -> str:
        return "cnn"

    @property
    def late_action(self) -> bool:
        """The action image joins after the first stage."""
        return self.action_input == "image" and self.action_stage > 0

    @property
    def stem_channels(self) -> int:
        image = 6 if self.late_action else self.in_channels
        return image + 2 * self.coord_channels + int(self.pos_channel)


def _conv(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.GELU(),
    )


class CNNDynamics(nn.Module):
    """``(images (B, 7, H, W), pos_cm (B, 2), action_xy (B, 2))`` -> next centre ``(B, 2)`` cm."""

    grid: torch.Tensor
    level_scale: torch.Tensor  # (2,)

    def __init__(self, cfg: CNNConfig) -> None:
        super().__init__()
        self.cfg = cfg
        stages: list[nn.Module] = []
        c_in = cfg.stem_channels
        for k, c in enumerate(cfg.channels):
            if cfg.late_action and k == cfg.action_stage:
                c_in += 1
            layers = [_conv(c_in, c, 2)] + [_conv(c, c, 1) for _ in range(cfg.convs_per_stage)]
            stages.append(nn.Sequential(*layers))
            c_in = c
        self.stages = nn.ModuleList(stages)
        n_extra = n_extra_inputs(cfg) + (2 if self._action_scalars else 0)
        n_feat = c_in * (3 if cfg.readout == "roi" else 1)
        self.levels = cfg.quantiles or (0.5,)
        self.median = self.levels.index(0.5)
        # per output axis, the factor on each level's distance from the median: 1 as
        # trained, fitted on held-out trials for an 80 % interval that covers 80 %
        # (grainctl.model.evaluate.calibrate_levels)
        self.register_buffer("level_scale", torch.ones(2))
        self.head = RegressionHead(
            n_feat + n_extra, cfg.head_hidden, cfg.dropout, 2 * len(self.levels)
        )
        s = cfg.image_size // cfg.pool
        ramp = (torch.arange(s, dtype=torch.float32) + 0.5) / s * 2.0 - 1.0  # (S,) in [-1, 1]
        # (1, 2, S, S): x then y coordinate planes.
        grid = torch.stack(torch.meshgrid(ramp, ramp, indexing="xy"), dim=0)[None]
        self.register_buffer("grid", grid, persistent=False)
        nn.init.zeros_(self.head.fc2.weight)
        nn.init.zeros_(self.head.fc2.bias)
        if len(self.levels) > 1:  # levels a tenth of out_scale_cm apart, the median at 0
            step = 0.1
            with torch.no_grad():
                bias = self.head.fc2.bias.view(2, len(self.levels))
                bias[:, 0] = -step * self.median
                bias[:, 1:] = math.log(math.expm1(step))

    @property
    def _action_scalars(self) -> bool:
        return self.cfg.action_scalars and self.cfg.action_input == "image"

    @property
    def _dtype(self) -> torch.dtype:
        return self.stages[0][0][0].weight.dtype  # type: ignore[index,no-any-return]

    def _to_grid(self, px: torch.Tensor) -> torch.Tensor:
        """``(B, 2)`` model pixels -> grid units ([-1, 1] across the image)."""
        return (px.float() + 0.5) / self.cfg.image_size * 2.0 - 1.0

    def _grid_pos(self, pos_cm: torch.Tensor) -> torch.Tensor:
        """``(B, 2)`` cm -> ``(B, 2)`` position in grid units."""
        scale = pos_cm.new_tensor(self.cfg.px_per_cm, dtype=torch.float32)
        offset = pos_cm.new_tensor(self.cfg.px_offset, dtype=torch.float32)
        return self._to_grid(pos_cm.float() * scale + offset)

    def _pos_plane(self, pos_cm: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """``(B, 2)`` cm -> ``(B, 1, S, S)`` Gaussian at the position."""
        centre = self._grid_pos(pos_cm)  # (B, 2)
        d2 = (self.grid.float() - centre[:, :, None, None]).pow(2).sum(1, keepdim=True)
        sigma = self.cfg.pos_sigma_px / self.cfg.image_size * 2.0
        return torch.exp(-d2 / (2 * sigma * sigma)).to(dtype)  # (B, 1, S, S)

    def _stem(
        self, images: torch.Tensor, pos_cm: torch.Tensor, n_img: int | None = None
    ) -> torch.Tensor:
        """``(B, >= C, H, W)`` -> stem input ``(B, stem_channels, H / pool, W / pool)``; with
        ``n_img``, only that many image channels (the others as before)."""
        if n_img is None:
            n_img = 6 if self.cfg.late_action else self.cfg.in_channels
        x = images[:, :n_img].to(self._dtype)  # (B, 6 or 7, H, W)
        if self.cfg.pool > 1:
            x = _avg_pool(x, self.cfg.pool)  # (B, 6 or 7, S, S)
        planes = [x]
        if self.cfg.coord_channels:
            planes.append(self.grid.to(x.dtype).expand(x.shape[0], -1, -1, -1))  # (B, 2, S, S)
        if self.cfg.pos_channel:
            planes.append(self._pos_plane(pos_cm, x.dtype))  # (B, 1, S, S)
        return torch.cat(planes, dim=1) if len(planes) > 1 else x

    def trunk(self, images: torch.Tensor, pos_cm: torch.Tensor) -> torch.Tensor:
        """Observation-only part: ``(B, >= 6, H, W)`` -> ``(B, C_k, h_k, w_k)`` before the
        action's stage (the stem input itself when the action joins at the input)."""
        x = self._stem(images, pos_cm)
        for stage in self.stages[: self.cfg.action_stage if self.cfg.late_action else 0]:
            x = stage(x)
        return x

    def _rest_features(
        self,
        h: torch.Tensor,
        action_img: torch.Tensor | None,
        pos_cm: torch.Tensor,
        action_xy: torch.Tensor,
    ) -> torch.Tensor:
        x = h
        start = self.cfg.action_stage if self.cfg.late_action else 0
        if self.cfg.late_action:
            assert action_img is not None
            size = (int(x.shape[-2]), int(x.shape[-1]))
            a = F.adaptive_avg_pool2d(action_img[:, None].to(x.dtype), size)  # (B, 1, h, w)
            x = torch.cat([x, a], dim=1)  # (B, C_k + 1, h, w)
        for stage in self.stages[start:]:
            x = stage(x)  # (B, C, h', w')
        return self._readout(x, pos_cm, action_xy)  # (B, C) or (B, 3C)

    def rest(
        self,
        h: torch.Tensor,
        action_img: torch.Tensor | None,
        pos_cm: torch.Tensor,
        action_xy: torch.Tensor,
    ) -> torch.Tensor:
        """From :meth:`trunk`'s output ``(B, C_k, h, w)`` and the action image ``(B, H, W)``
        (late fusion only) to the next centre's levels ``(B, L, 2)`` cm."""
        feats = self._rest_features(h, action_img, pos_cm, action_xy)
        return self._head(feats, pos_cm, action_xy)

    def features(
        self, images: torch.Tensor, pos_cm: torch.Tensor, action_xy: torch.Tensor
    ) -> torch.Tensor:
        """``(B, 7, H, W)`` -> readout features ``(B, C)`` (``(B, 3C)`` with ``roi``)."""
        action_img = images[:, 6] if self.cfg.late_action else None
        return self._rest_features(self.trunk(images, pos_cm), action_img, pos_cm, action_xy)

    def _readout(
        self, x: torch.Tensor, pos_cm: torch.Tensor, action_xy: torch.Tensor
    ) -> torch.Tensor:
        pooled = x.mean(dim=(2, 3))  # (B, C)
        if self.cfg.readout == "mean":
            return pooled
        points = torch.stack([self._grid_pos(pos_cm), self._to_grid(action_xy)], dim=1)  # (B, 2, 2)
        read = F.grid_sample(x.float(), points[:, :, None, :], align_corners=False)  # (B, C, 2, 1)
        return torch.cat([pooled, read.flatten(1).to(pooled.dtype)], dim=1)  # (B, 3C)

    def _head(
        self, feats: torch.Tensor, pos_cm: torch.Tensor, action_xy: torch.Tensor
    ) -> torch.Tensor:
        h = feats.to(self.head.fc1.weight.dtype)  # the head may run in float32 under bf16
        extras = head_extras(self.cfg, pos_cm, action_xy, h.dtype)  # each (B, 2)
        if self._action_scalars:
            extras.append((action_xy / self.cfg.image_size).to(h.dtype))
        out = self.head(torch.cat([h, *extras], dim=1) if extras else h)  # (B, 2 L)
        out = monotone_levels(out.view(-1, 2, len(self.levels)))  # (B, L, 2)
        if len(self.levels) > 1 and bool((self.level_scale != 1.0).any()):
            med = out[:, self.median : self.median + 1]  # (B, 1, 2)
            out = med + (out - med) * self.level_scale.to(out.dtype)
        return to_position(self.cfg, out, pos_cm[:, None])  # (B, L, 2) cm

    def forward(
        self,
        images: torch.Tensor,
        pos_cm: torch.Tensor,
        action_xy: torch.Tensor,
        levels: bool = False,
    ) -> torch.Tensor:
        """The next centre ``(B, 2)`` cm (the median); with ``levels`` its quantiles at
        :attr:`levels`, ``(B, L, 2)`` cm."""
        h = self.trunk(images, pos_cm)
        action_img = images[:, 6] if self.cfg.late_action else None  # (B, H, W)
        out = self.rest(h, action_img, pos_cm, action_xy)  # (B, L, 2)
        return out if levels else out[:, self.median]

    def fold_batch_norms(self) -> None:
        """For inference: each eval-mode batch norm folded into the convolution before it
        (``w * γ / √(σ² + ε)``, bias ``β - μ γ / √(σ² + ε)``), which then carries a bias;
        the same function with one pass over each activation less."""
        for layer in self.modules():
            if not (isinstance(layer, nn.Sequential) and len(layer) == 3):
                continue
            conv, bn = layer[0], layer[1]
            if not (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)):
                continue
            assert bn.running_var is not None and bn.running_mean is not None
            with torch.no_grad():
                scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)  # (C,)
                shift = bn.bias - bn.running_mean * scale  # (C,)
                conv.weight.mul_(scale.view(-1, 1, 1, 1).to(conv.weight.dtype))
                bias = shift if conv.bias is None else conv.bias * scale + shift
                conv.bias = nn.Parameter(bias.to(conv.weight.dtype), requires_grad=False)
            layer[1] = nn.Identity()

    def decide(
        self,
        obs: torch.Tensor,
        pos_cm: torch.Tensor,
        action_imgs: torch.Tensor,
        action_xy: torch.Tensor,
    ) -> torch.Tensor:
        """Every action for every obstacle: ``(K, A, 2)`` cm, the median of
        :meth:`decide_levels`."""
        return self.decide_levels(obs, pos_cm, action_imgs, action_xy)[:, :, self.median]

    def decide_levels(
        self,
        obs: torch.Tensor,
        pos_cm: torch.Tensor,
        action_imgs: torch.Tensor,
        action_xy: torch.Tensor,
    ) -> torch.Tensor:
        """Every action for every obstacle: ``obs (K, 6, H, W)`` (Δx, x; others masked),
        ``pos_cm (K, 2)``, ``action_imgs (A, H, W)``, ``action_xy (A, 2)`` -> the next
        centre's levels ``(K, A, L, 2)`` cm.

        The same numbers as one forward per candidate, computed without repeating what
        does not depend on the action: with the action at the input, the first
        convolution is split into its observation part (K times) and its action part
        (A times) and summed, since both are linear, and the maps are computed only where
        each action changes them (:meth:`_local_features`); with late fusion the trunk runs K
        times; with the action as a vector everything but the head runs K times.
        """
        k, a = obs.shape[0], action_imgs.shape[0]
        pos, axy = per_candidate(pos_cm, action_xy)  # (K * A, 2) each
        if self.cfg.action_input == "vector":
            feats = self._rest_features(self.trunk(obs, pos_cm), None, pos_cm, action_xy[:1])
            out = self._head(feats.repeat_interleave(a, dim=0), pos, axy)  # (K * A, L, 2)
        elif self.cfg.late_action:
            h = self.trunk(obs, pos_cm).repeat_interleave(a, dim=0)  # (K * A, C, h, w)
            out = self.rest(h, action_imgs.repeat(k, 1, 1), pos, axy)
        else:
            local = self._local_features(obs, pos_cm, action_imgs)
            if local is None:
                x = self._first_stage_split(obs, pos_cm, action_imgs)  # (K * A, C1, S/2, S/2)
                for stage in self.stages[1:]:
                    x = stage(x)  # (K * A, C, h, w)
                local = self._readout(x, pos, axy)  # (K * A, C)
            out = self._head(local, pos, axy)
        return out.view(k, a, len(self.levels), 2)

    def _local_features(
        self, obs: torch.Tensor, pos_cm: torch.Tensor, action_imgs: torch.Tensor
    ) -> torch.Tensor | None:
        """The mean readout of every (obstacle, action) pair ``(K * A, C)``, computed only
        where the action changes the feature maps; None where that would not save work.

        An action image is zero outside its square, so it changes the first convolution's
        output only on a small box, and each later 3x3 convolution only on the outputs
        whose receptive field meets the box before. Outside its last box, every pair's
        maps are the action-free maps of its obstacle (computed K times). So each pair
        computes its last box (one size for every action) and the boxes that feed it,
        back to the first convolution's output, exactly; its readout is the action-free
        mean with the last box's share replaced. Box positions outside a map are zero,
        as the convolutions' padding is. The numbers are those of the full maps, to
        float rounding.
        """
        if self.cfg.readout != "mean":
            return None
        # conv -> norm -> GELU, in order
        blocks: list[nn.Sequential] = [blk for stage in self.stages for blk in stage]  # type: ignore[attr-defined]
        convs: list[nn.Conv2d] = [blk[0] for blk in blocks]  # type: ignore[misc]
        y_obs, y_act, act = self._first_conv_split(obs, pos_cm, action_imgs)  # (K | A, C1, h, w)
        boxes, sizes = _action_boxes(act, [c.stride[0] for c in convs])
        full = sum(n[0] * n[1] * c.out_channels for n, c in zip(sizes, convs, strict=True))
        local = sum(b[2] * b[3] * c.out_channels for b, c in zip(boxes, convs, strict=True))
        if local > 0.6 * full:
            return None
        k = y_obs.shape[0]
        act0 = blocks[0][2]  # type: ignore[index]
        norm0 = blocks[0][1]  # type: ignore[index]
        base = act0(norm0(y_obs))  # the action-free maps: (K, C1, h, w)
        for blk in blocks[1:]:
            base = blk(base)  # (K, C, h_L, w_L)
        x = _boxes(y_obs, boxes[0]) + _own_boxes(y_act, boxes[0])[None]  # (K, A, C1, h, w)
        x = act0(norm0(x.flatten(0, 1))) * _inside(boxes[0], sizes[0], x.dtype).repeat(k, 1, 1, 1)
        for blk, conv, box, size in zip(blocks[1:], convs[1:], boxes[1:], sizes[1:], strict=True):
            x = F.conv2d(x, conv.weight, conv.bias, conv.stride, 0)  # (K * A, C, h, w)
            x = blk[2](blk[1](x))  # type: ignore[index]
            x = x * _inside(box, size, x.dtype).repeat(k, 1, 1, 1)
        old = _boxes(base, boxes[-1]) * _inside(boxes[-1], sizes[-1], x.dtype)  # (K, A, C, h, w)
        total = base.sum((2, 3))[:, None] + (x.view(old.shape) - old).sum((3, 4))  # (K, A, C)
        return (total / (sizes[-1][0] * sizes[-1][1])).flatten(0, 1)  # (K * A, C)

    def _first_stage_split(
        self, obs: torch.Tensor, pos_cm: torch.Tensor, action_imgs: torch.Tensor
    ) -> torch.Tensor:
        """Stage 0 for every (obstacle, action) pair with the action at the input:
        ``conv(obs ++ action) = conv_obs(obs) + conv_action(action)`` (no bias)."""
        y_obs, y_act, _ = self._first_conv_split(obs, pos_cm, action_imgs)
        first = self.stages[0][0]  # type: ignore[index]  # conv -> batch norm -> GELU
        y = (y_obs[:, None] + y_act[None]).flatten(0, 1)  # (K * A, C1, S/2, S/2)
        y = first[2](first[1](y))  # type: ignore[index]
        for layer in self.stages[0][1:]:  # type: ignore[index]
            y = layer(y)
        return y

    def _first_conv_split(
        self, obs: torch.Tensor, pos_cm: torch.Tensor, action_imgs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The first convolution's observation part ``(K, C1, S/2, S/2)`` (with its bias)
        and action part ``(A, C1, S/2, S/2)`` (without), whose sum is its output, and the
        (pooled) action images it took ``(A, 1, S, S)``."""
        dtype = self._dtype
        stem = self._stem(obs, pos_cm, n_img=6)  # (K, stem - 1, S, S): no action channel
        act = action_imgs[:, None].to(dtype)  # (A, 1, H, W)
        if self.cfg.pool > 1:
            act = _avg_pool(act, self.cfg.pool)  # (A, 1, S, S)
        first = self.stages[0][0]  # type: ignore[index]  # conv -> batch norm -> GELU
        conv: nn.Conv2d = first[0]  # type: ignore[index,assignment]
        w = conv.weight  # (C1, stem, 3, 3), the action is input channel 6
        w_obs = torch.cat([w[:, :6], w[:, 7:]], dim=1)
        # the bias (a folded batch norm's) once, with the observation part; channels-last,
        # which oneDNN runs about 2x faster for this few channels
        cl = torch.channels_last
        y_obs = F.conv2d(
            stem.contiguous(memory_format=cl), w_obs.contiguous(memory_format=cl), conv.bias, 2, 1
        ).contiguous()  # (K, C1, S/2, S/2)
        y_act = F.conv2d(act, w[:, 6:7], None, 2, 1)  # (A, C1, S/2, S/2)
        return y_obs, y_act, act


def _avg_pool(x: torch.Tensor, p: int) -> torch.Tensor:
    """``(B, C, H, W)`` -> ``(B, C, H / p, W / p)``: the mean of each p x p block, as a sum
    of strided views (about 4x faster than ``F.avg_pool2d`` on the CPU here)."""
    out = sum(x[..., i::p, j::p] for i in range(p) for j in range(p))
    assert isinstance(out, torch.Tensor)
    return out * (1.0 / (p * p))


# A box per action on a feature map: row origins, column origins (A each), height, width.
Boxes = tuple[list[int], list[int], int, int]


def _action_boxes(
    act: torch.Tensor, strides: list[int]
) -> tuple[list[Boxes], list[tuple[int, int]]]:
    """Where each action image ``act (A, 1, S, S)`` changes each block's output (3x3
    convolutions, padding 1, of ``strides``): per block, the boxes and the map's size.
    The last boxes cover all the action reaches; each earlier one is the receptive field
    of the box after it."""
    a = act[:, 0].abs()  # (A, S, S)
    size = (a.shape[1], a.shape[2])
    spans: list[list[tuple[int, int]]] = []  # per axis, per action: first and last
    for hit in (a.amax(2) > 0, a.amax(1) > 0):  # rows, columns: (A, S)
        axis = []
        for row in hit.tolist():
            on = [i for i, v in enumerate(row) if v] or [0]
            axis.append((on[0], on[-1]))
        spans.append(axis)
    sizes = []
    for st in strides:  # a changed input p reaches outputs o with s*o - 1 <= p <= s*o + 1
        size = ((size[0] - 1) // st + 1, (size[1] - 1) // st + 1)
        spans = [
            [(max(0, -(-(lo - 1) // st)), min(n - 1, (hi + 1) // st)) for lo, hi in axis]
            for axis, n in zip(spans, size, strict=True)
        ]
        sizes.append(size)
    h, w = (max(hi - lo for lo, hi in axis) + 1 for axis in spans)
    rows = [min(lo, sizes[-1][0] - h) for lo, _ in spans[0]]
    cols = [min(lo, sizes[-1][1] - w) for lo, _ in spans[1]]
    boxes = [(rows, cols, h, w)]
    for st in reversed(strides[1:]):  # the input box of each box
        rows, cols = [st * r - 1 for r in rows], [st * c - 1 for c in cols]
        h, w = st * (h - 1) + 3, st * (w - 1) + 3
        boxes.append((rows, cols, h, w))
    return boxes[::-1], sizes


def _pad_for(x: torch.Tensor, box: Boxes) -> tuple[torch.Tensor, int]:
    """``x (N, C, H, W)`` zero-padded so that every box lies inside, and the padding."""
    rows, cols, h, w = box
    pad = max(0, -min(rows), -min(cols), max(rows) + h - x.shape[2], max(cols) + w - x.shape[3])
    return (F.pad(x, (pad, pad, pad, pad)) if pad else x), pad


def _boxes(x: torch.Tensor, box: Boxes) -> torch.Tensor:
    """Every action's box of every map: ``x (N, C, H, W)`` -> ``(N, A, C, h, w)``."""
    xp, p = _pad_for(x, box)
    rows, cols, h, w = box
    return torch.stack(
        [xp[:, :, r + p : r + p + h, c + p : c + p + w] for r, c in zip(rows, cols, strict=True)],
        dim=1,
    )


def _own_boxes(x: torch.Tensor, box: Boxes) -> torch.Tensor:
    """Map ``a``'s own box ``a``: ``x (A, C, H, W)`` -> ``(A, C, h, w)``."""
    xp, p = _pad_for(x, box)
    rows, cols, h, w = box
    return torch.stack(
        [
            xp[a, :, r + p : r + p + h, c + p : c + p + w]
            for a, (r, c) in enumerate(zip(rows, cols, strict=True))
        ]
    )


def _inside(box: Boxes, size: tuple[int, int], dtype: torch.dtype) -> torch.Tensor:
    """``(A, 1, h, w)``: 1 where box ``a`` lies inside a map of ``size``, else 0."""
    rows, cols, h, w = box
    r = torch.tensor(rows)[:, None] + torch.arange(h)  # (A, h)
    c = torch.tensor(cols)[:, None] + torch.arange(w)  # (A, w)
    ok = ((r >= 0) & (r < size[0]))[:, :, None] & ((c >= 0) & (c < size[1]))[:, None, :]
    return ok[:, None].to(dtype)
