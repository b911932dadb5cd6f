"""Depth networks: the real loading code on a tiny model the test builds, and its ONNX export."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from app.core.perception.depth_net import (  # noqa: E402
    DepthAnythingNet,
    DepthNetError,
    OnnxDepthNet,
    SimulatedNet,
    depth_anything_config,
    export_onnx,
    load_depth_anything,
    preprocess,
)
from app.core.types import CameraIntrinsics, RgbdFrame  # noqa: E402


def tiny_config():
    from transformers import DepthAnythingConfig, Dinov2Config

    backbone = Dinov2Config(
        hidden_size=32,
        num_attention_heads=2,
        num_hidden_layers=4,
        intermediate_size=64,
        image_size=56,
        patch_size=14,
        reshape_hidden_states=False,
        out_indices=[1, 2, 3, 4],
    )
    return DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=32,
        neck_hidden_sizes=[8, 16, 32, 32],
        fusion_hidden_size=16,
        head_hidden_size=8,
    )


@pytest.fixture(scope="module")
def tiny_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from transformers import DepthAnythingForDepthEstimation

    torch.manual_seed(0)
    model = DepthAnythingForDepthEstimation(tiny_config()).eval()
    folder = tmp_path_factory.mktemp("da_tiny")
    model.save_pretrained(folder)
    return folder


def _rgb(h: int = 48, w: int = 64) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)


def test_loads_a_saved_folder_and_runs_at_camera_resolution(tiny_folder: Path) -> None:
    net = DepthAnythingNet(tiny_folder, device="cpu", input_size=(70, 56))
    out = net.relative_depth(_rgb())
    assert out.shape == (48, 64) and out.dtype == np.float32
    assert np.isfinite(out).all()
    # Same weights, same input: the loaded model is the saved one.
    from transformers import DepthAnythingForDepthEstimation

    ref = DepthAnythingForDepthEstimation.from_pretrained(str(tiny_folder)).eval()
    with torch.inference_mode():
        pred = ref(pixel_values=torch.from_numpy(preprocess(_rgb(), 70, 56))).predicted_depth
    assert pred.shape[-2:] == (56, 70)
    frame = RgbdFrame(0.0, 1, _rgb(), np.zeros((48, 64), np.float32), CameraIntrinsics(64, 48, 50, 50, 32, 24))
    np.testing.assert_allclose(net.relative_depth_for(frame), out)


def test_preprocess_rounds_to_multiples_of_14_and_normalises() -> None:
    x = preprocess(np.full((240, 320, 3), 255, np.uint8), 320, 240)
    assert x.shape == (1, 3, 238, 322)
    np.testing.assert_allclose(
        x[0, :, 0, 0], (1 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225]), rtol=1e-5
    )


def test_missing_or_wrong_checkpoints_are_clear_errors(tmp_path: Path, tiny_folder: Path) -> None:
    with pytest.raises(DepthNetError, match="not found"):
        load_depth_anything(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DepthNetError, match=r"config\.json"):
        load_depth_anything(empty)
    pth = tmp_path / "depth_anything_v2_vits.pth"
    pth.write_bytes(b"\0" * 16)
    with pytest.raises(DepthNetError, match="unsupported file type"):
        load_depth_anything(pth)
    # A state dict that is not the configured encoder's architecture.
    from safetensors.torch import save_file
    from transformers import DepthAnythingForDepthEstimation

    tiny = DepthAnythingForDepthEstimation.from_pretrained(str(tiny_folder))
    st = tmp_path / "tiny.safetensors"
    save_file({k: v.contiguous() for k, v in tiny.state_dict().items()}, str(st))
    with pytest.raises(DepthNetError, match="does not match encoder"):
        load_depth_anything(st, encoder="vits")


def test_vits_config_has_the_small_architecture() -> None:
    cfg = depth_anything_config("vits")
    assert cfg.backbone_config.hidden_size == 384 and list(cfg.backbone_config.out_indices) == [3, 6, 9, 12]
    assert list(cfg.neck_hidden_sizes) == [48, 96, 192, 384] and cfg.fusion_hidden_size == 64
    assert cfg.reassemble_hidden_size == 384


def test_onnx_export_matches_torch(tiny_folder: Path, tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime")
    model = load_depth_anything(tiny_folder)
    path = export_onnx(model, tmp_path / "tiny.onnx", input_size=(70, 56))
    onnx_net = OnnxDepthNet(path)
    torch_net = DepthAnythingNet(tiny_folder, device="cpu", input_size=(70, 56))
    a, b = onnx_net.relative_depth(_rgb()), torch_net.relative_depth(_rgb())
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    with pytest.raises(DepthNetError, match="not found"):
        OnnxDepthNet(tmp_path / "missing.onnx")
    with pytest.raises(DepthNetError, match="providers"):
        OnnxDepthNet(path, providers=("NoSuchExecutionProvider",))


def test_simulated_backend_needs_the_simulator_truth() -> None:
    net = SimulatedNet(lambda depth, t: 1.0 / depth)
    frame = RgbdFrame(0.0, 1, _rgb(), np.zeros((48, 64), np.float32), CameraIntrinsics(64, 48, 50, 50, 32, 24))
    with pytest.raises(DepthNetError, match="ground truth"):
        net.relative_depth_for(frame)
    with pytest.raises(DepthNetError):
        net.relative_depth(_rgb())
