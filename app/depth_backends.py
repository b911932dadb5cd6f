"""Builds the configured depth network (composition root helper).

A missing or wrong checkpoint is a :class:`~app.core.perception.depth_net.DepthNetError`
at start-up naming the path and the expected format, never a download.
"""

from __future__ import annotations

from app.core.perception.depth_net import DepthAnythingNet, DepthNet, DepthNetError, OnnxDepthNet
from app.settings import Settings


def build_depth_net(settings: Settings) -> DepthNet | None:
    dn = settings.perception.depth_net
    if dn.backend == "none":
        return None
    if dn.backend == "simulated":
        raise DepthNetError("simulated", None, "the simulated backend exists only inside `rnav sim`")
    if dn.weights is None:
        raise DepthNetError(dn.backend, None, "perception.depth_net.weights is not set (a local checkpoint path)")
    if dn.backend == "depth_anything_v2":
        return DepthAnythingNet(dn.weights, dn.encoder, dn.device, dn.half, (dn.input_width, dn.input_height))
    return OnnxDepthNet(dn.weights, dn.onnx_providers)
