"""Relative-depth backends behind one interface.

Every backend has ``relative_depth(rgb) -> (H, W) float32`` (larger = nearer: Depth
Anything's affine-invariant inverse depth) at the camera's resolution, and
``relative_depth_for(frame)`` which the pipeline calls (the simulated backend needs the
simulator's truth carried by the frame).

- ``depth_anything_v2``: transformers' ``DepthAnythingForDepthEstimation`` loaded from a local
  folder (``config.json`` + weights, as ``save_pretrained`` writes it) or a single
  ``.safetensors`` file in the same format (the architecture then comes from ``encoder``).
  Nothing is ever downloaded. Runs on CUDA when available (optionally float16), else CPU.
- ``onnx``: the same network exported with :func:`export_onnx`, run by onnxruntime with the
  configured execution providers (CPU here; CUDA or TensorRT on the Jetson).
- ``simulated``: the simulator-only stand-in (:class:`sitl.sensor.SimulatedDepthNet`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, Protocol

import cv2
import numpy as np

from app.core.types import RgbdFrame

log = logging.getLogger(__name__)

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


class DepthNetError(RuntimeError):
    """A depth network could not be loaded or run.

    Attributes
    ----------
    backend : which backend.
    path : the checkpoint path involved (or None).
    reason : what went wrong and what was expected.
    """

    def __init__(self, backend: str, path: Path | None, reason: str) -> None:
        where = f" ({path})" if path is not None else ""
        super().__init__(f"{backend}{where}: {reason}")
        self.backend, self.path, self.reason = backend, path, reason


class DepthNet(Protocol):
    """A relative-depth network.

    ``sim_latency_s``: lock-step only, the simulated time one inference is charged (a real
    network takes its own wall time: 0).
    """

    name: str
    device: str
    sim_latency_s: float

    def relative_depth(self, rgb: np.ndarray) -> np.ndarray: ...

    def relative_depth_for(self, frame: RgbdFrame) -> np.ndarray: ...


def _round14(n: int) -> int:
    return max(14, round(n / 14) * 14)


def preprocess(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (1, 3, h, w) float32, h and w multiples of 14, ImageNet-normalised."""
    w, h = _round14(width), _round14(height)
    img = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_CUBIC).astype(np.float32) / 255.0
    img = (img - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(img.transpose(2, 0, 1)[None])


def postprocess(pred: np.ndarray, width: int, height: int) -> np.ndarray:
    """Network output (1, h, w) or (h, w) -> (height, width) float32 (bilinear)."""
    p = np.asarray(pred, dtype=np.float32).reshape(pred.shape[-2], pred.shape[-1])
    return cv2.resize(p, (width, height), interpolation=cv2.INTER_LINEAR)


def depth_anything_config(encoder: Literal["vits", "vitb", "vitl"]) -> Any:
    """The transformers config of Depth Anything V2 for an encoder size."""
    from transformers import DepthAnythingConfig, Dinov2Config

    # hidden size, heads, layers, neck widths, fusion width, backbone layers tapped (1-based)
    sizes: dict[str, tuple[int, int, int, list[int], int, list[int]]] = {
        "vits": (384, 6, 12, [48, 96, 192, 384], 64, [3, 6, 9, 12]),
        "vitb": (768, 12, 12, [96, 192, 384, 768], 128, [3, 6, 9, 12]),
        "vitl": (1024, 16, 24, [256, 512, 1024, 1024], 256, [5, 12, 18, 24]),
    }
    hidden, heads, layers, neck, fusion, idx = sizes[encoder]
    backbone_kwargs: dict[str, Any] = {"out_indices": idx}  # accepted through the backbone mixin
    backbone = Dinov2Config(
        hidden_size=hidden,
        num_attention_heads=heads,
        num_hidden_layers=layers,
        reshape_hidden_states=False,
        image_size=518,
        patch_size=14,
        **backbone_kwargs,
    )
    return DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=hidden,
        neck_hidden_sizes=neck,
        fusion_hidden_size=fusion,
        head_hidden_size=32,
        depth_estimation_type="relative",
    )


def load_depth_anything(path: Path, encoder: Literal["vits", "vitb", "vitl"] = "vits") -> Any:
    """Load ``DepthAnythingForDepthEstimation`` from a local folder or ``.safetensors`` file.

    Raises :class:`DepthNetError` naming the path and the expected format.
    """
    from transformers import DepthAnythingForDepthEstimation

    expected = (
        "a folder written by save_pretrained (config.json + model.safetensors), "
        "or a .safetensors file of such a model's state dict"
    )
    path = Path(path)
    if not path.exists():
        raise DepthNetError("depth_anything_v2", path, f"not found; expected {expected}")
    try:
        if path.is_dir():
            if not (path / "config.json").exists():
                raise DepthNetError("depth_anything_v2", path, f"no config.json; expected {expected}")
            model = DepthAnythingForDepthEstimation.from_pretrained(str(path), local_files_only=True)
        elif path.suffix == ".safetensors":
            from safetensors.torch import load_file

            model = DepthAnythingForDepthEstimation(depth_anything_config(encoder))
            state = load_file(str(path))
            own = model.state_dict()
            missing = [k for k in own if k not in state]
            unexpected = [k for k in state if k not in own]
            shaped = [k for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
            if missing or unexpected or shaped:
                eg = ""
                if shaped:
                    k = shaped[0]
                    eg = f", e.g. {k}: file {tuple(state[k].shape)}, model {tuple(own[k].shape)}"
                raise DepthNetError(
                    "depth_anything_v2",
                    path,
                    f"state dict does not match encoder {encoder!r}: {len(shaped)} tensors of another shape{eg}; "
                    f"{len(missing)} missing, {len(unexpected)} unexpected keys",
                )
            model.load_state_dict(state, strict=True)
        else:
            raise DepthNetError(
                "depth_anything_v2", path, f"unsupported file type {path.suffix!r}; expected {expected}"
            )
    except DepthNetError:
        raise
    except (OSError, ValueError, RuntimeError, KeyError) as e:
        raise DepthNetError("depth_anything_v2", path, f"could not load ({e}); expected {expected}") from e
    model.eval()
    return model


class DepthAnythingNet:
    """Depth Anything V2 through transformers (torch)."""

    name = "depth_anything_v2"
    sim_latency_s = 0.0

    def __init__(
        self,
        path: Path,
        encoder: Literal["vits", "vitb", "vitl"] = "vits",
        device: Literal["auto", "cpu", "cuda"] = "auto",
        half: bool = False,
        input_size: tuple[int, int] = (420, 238),
        model: Any | None = None,
    ) -> None:
        import torch

        self._torch = torch
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        if device == "cuda" and not torch.cuda.is_available():
            raise DepthNetError(self.name, path, "device 'cuda' requested but torch sees no CUDA device")
        self.device = device
        self.model = model if model is not None else load_depth_anything(path, encoder)
        self.dtype = torch.float16 if (half and device == "cuda") else torch.float32
        self.model.to(device=device, dtype=self.dtype)
        self.input_size = input_size
        self.last_ms = float("nan")

    def relative_depth(self, rgb: np.ndarray) -> np.ndarray:
        torch = self._torch
        t0 = time.perf_counter()
        h, w = rgb.shape[:2]
        x = torch.from_numpy(preprocess(rgb, *self.input_size)).to(self.device, self.dtype)
        with torch.inference_mode():
            pred = self.model(pixel_values=x).predicted_depth
        out = postprocess(pred.float().cpu().numpy(), w, h)
        self.last_ms = (time.perf_counter() - t0) * 1e3
        return out

    def relative_depth_for(self, frame: RgbdFrame) -> np.ndarray:
        if frame.rgb is None:
            raise DepthNetError(self.name, None, "the frame has no RGB image")
        return self.relative_depth(frame.rgb)


def export_onnx(model: Any, out_path: Path, input_size: tuple[int, int] = (420, 238), opset: int = 17) -> Path:
    """Export a Depth Anything model to ONNX (input ``pixel_values`` (1, 3, h, w), output ``predicted_depth``)."""
    import torch

    w, h = _round14(input_size[0]), _round14(input_size[1])
    dummy = torch.zeros(1, 3, h, w, dtype=torch.float32)
    model = model.to("cpu", torch.float32).eval()

    class _Wrap(torch.nn.Module):
        def __init__(self, m: Any) -> None:
            super().__init__()
            self.m = m

        def forward(self, pixel_values: Any) -> Any:
            return self.m(pixel_values=pixel_values).predicted_depth

    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        _Wrap(model),
        (dummy,),
        str(out_path),
        input_names=["pixel_values"],
        output_names=["predicted_depth"],
        opset_version=opset,
        dynamo=False,
    )
    return out_path


class OnnxDepthNet:
    """The exported network run by onnxruntime."""

    name = "onnx"
    sim_latency_s = 0.0

    def __init__(self, path: Path, providers: tuple[str, ...] = ("CPUExecutionProvider",)) -> None:
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise DepthNetError(self.name, path, "not found; expected an .onnx file written by `rnav export-onnx`")
        available = ort.get_available_providers()
        use = [p for p in providers if p in available]
        if not use:
            raise DepthNetError(self.name, path, f"none of the providers {list(providers)} is available ({available})")
        try:
            so = ort.SessionOptions()
            so.intra_op_num_threads = 1
            self.session = ort.InferenceSession(str(path), sess_options=so, providers=use)
        except Exception as e:  # onnxruntime raises its own exception types
            raise DepthNetError(self.name, path, f"onnxruntime could not load it: {e}") from e
        inp = self.session.get_inputs()[0]
        self._input_name = inp.name
        shape = inp.shape
        self.input_size = (int(shape[3]), int(shape[2]))
        self.device = use[0]
        self.last_ms = float("nan")

    def relative_depth(self, rgb: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        h, w = rgb.shape[:2]
        x = preprocess(rgb, *self.input_size)
        (pred,) = self.session.run(None, {self._input_name: x})
        out = postprocess(pred, w, h)
        self.last_ms = (time.perf_counter() - t0) * 1e3
        return out

    def relative_depth_for(self, frame: RgbdFrame) -> np.ndarray:
        if frame.rgb is None:
            raise DepthNetError(self.name, None, "the frame has no RGB image")
        return self.relative_depth(frame.rgb)


class SimulatedNet:
    """The simulator-only backend: relative depth derived from the frame's ground truth.

    ``model`` maps (true depth (H, W), time) to relative depth (sitl.sensor.SimulatedDepthNet);
    ``sim_latency_s`` is the inference time charged to the simulated clock (lock-step), s.
    """

    name = "simulated"
    device = "cpu"
    #: its model touches only its own state (the simulator's network model and its noise):
    #: lock-step may run it while its latency passes (:meth:`drivers.clock.Clock.offload`)
    self_contained = True

    def __init__(self, model: Callable[[np.ndarray, float], np.ndarray], sim_latency_s: float = 0.0) -> None:
        self._model = model
        self.sim_latency_s = sim_latency_s
        self.last_ms = float("nan")

    def relative_depth(self, rgb: np.ndarray) -> np.ndarray:
        raise DepthNetError(self.name, None, "needs the simulator's ground truth: use relative_depth_for(frame)")

    def relative_depth_for(self, frame: RgbdFrame) -> np.ndarray:
        if frame.truth_depth_m is None:
            raise DepthNetError(self.name, None, "the frame carries no simulator ground truth (not a simulated camera)")
        if frame.rgb is None:
            raise DepthNetError(self.name, None, "the frame has no RGB image (the network's input)")
        t0 = time.perf_counter()
        out = self._model(frame.truth_depth_m, frame.t_s)
        self.last_ms = (time.perf_counter() - t0) * 1e3
        return out
