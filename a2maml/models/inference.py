"""Inference-only rewrites of a trained model: the same function, fewer operations per decision."""
from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval


def fold_batch_norm(model: nn.Module) -> nn.Module:
    """An eval-mode copy of ``model`` in which every ``Conv2d`` directly followed by a
    ``BatchNorm2d`` inside an ``nn.Sequential`` is one convolution with the normalisation folded
    into its weights (W' = W * gamma / sqrt(var + eps), b' = (b - mean) * gamma / sqrt(var + eps)
    + beta, with the running statistics), the BatchNorm replaced by ``nn.Identity``.

    Outputs equal the eval-mode model's up to float rounding (tested); about a ninth less time
    per ego decision on the quick preset (docs/benchmarks.md). ``model`` itself is left as it
    was, so training can go on with it; the copy is for driving only (it has no BatchNorm to
    train). Channels-last convolutions stay channels-last.
    """
    folded = copy.deepcopy(model).eval()
    for seq in folded.modules():
        if not isinstance(seq, nn.Sequential):
            continue
        for i in range(len(seq) - 1):
            conv, norm = seq[i], seq[i + 1]
            if isinstance(conv, nn.Conv2d) and isinstance(norm, nn.BatchNorm2d) and norm.track_running_stats:
                fused = fuse_conv_bn_eval(conv, norm)
                if conv.weight.is_contiguous(memory_format=torch.channels_last):
                    fused = fused.to(memory_format=torch.channels_last)
                seq[i], seq[i + 1] = fused, nn.Identity()
    return folded
