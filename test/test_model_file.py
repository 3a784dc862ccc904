"""Model files: bit-exact round trip, hash verification, mismatch and pickle refusal, inference API."""

from __future__ import annotations

import json
import pickle
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from deep_speed_ins.errors import ModelFileError
from deep_speed_ins.speed.architecture import DefaultSpeedNetConfig, Normalization
from deep_speed_ins.speed.inference import SpeedEstimator
from deep_speed_ins.speed.model_file import load_weights, read_metadata, save_model, weights_sha256
from deep_speed_ins.speed.network import DefaultSpeedNet, PaperSpeedNet, load_network

HYPER = {"window_samples": 200, "width": 16, "depth": 3, "kernel": 5, "hidden": 16}
NORM = Normalization(0.8, 5.7, 0.9, 0.6, 9.9, 1.8)


def _windows(b: int) -> np.ndarray:
    rng = np.random.default_rng(1)
    x = rng.normal(0.0, 1.0, (b, 200, 6)).astype(np.float32)
    x[:, :, 4] += 9.81
    return x


def _save_default(path: Path, storage: str = "float16") -> DefaultSpeedNet:
    torch.manual_seed(0)
    net = DefaultSpeedNet(DefaultSpeedNetConfig(**HYPER, normalization=NORM))
    save_model(
        path,
        net,
        architecture="default",
        hyperparameters=HYPER,
        window_s=2.0,
        rate_hz=100.0,
        normalization=NORM,
        storage_dtype=storage,
        extra_metadata={"variance_scale": 1.5, "metrics": {"lso_speed_rmse_mps": 0.2}},
    )
    return net


def test_round_trip_is_bit_exact(tmp_path: Path) -> None:
    path = tmp_path / "m.safetensors"
    _save_default(path)
    first = SpeedEstimator.load(path, expected_window_s=2.0, expected_rate_hz=100.0)
    second = SpeedEstimator.load(path)
    x = _windows(7)
    a, b = first.predict(x), second.predict(x)
    assert a.speed_mps.dtype == np.float32
    assert a.speed_mps.shape == (7,)
    for field in ("speed_mps", "variance_mps2", "horizontal_mps", "vertical_variance_mps2"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert first.provides_components
    assert first.window_samples == 200
    assert first.window_s == 2.0
    assert first.rate_hz == 100.0
    assert first.metadata["variance_scale"] == 1.5
    # Saving the loaded weights again gives the same hash: the float16 storage is a fixed point.
    path2 = tmp_path / "again.safetensors"
    loaded, _ = load_network(path)
    save_model(
        path2,
        loaded,
        architecture="default",
        hyperparameters=HYPER,
        window_s=2.0,
        rate_hz=100.0,
        normalization=NORM,
    )
    assert read_metadata(path2)["weights_sha256"] == read_metadata(path)["weights_sha256"]


def test_float16_storage_is_close_to_float32(tmp_path: Path) -> None:
    net = _save_default(tmp_path / "h.safetensors")
    x = _windows(64)
    net.eval()
    with torch.inference_mode():
        ref = net(torch.from_numpy(x)).speed_mps.numpy()
    est = SpeedEstimator.load(tmp_path / "h.safetensors").predict(x)
    np.testing.assert_allclose(est.speed_mps, ref, atol=2e-3, rtol=2e-3)
    np.testing.assert_allclose(
        est.variance_mps2,
        1.5 * np.exp(net(torch.from_numpy(x)).speed_logvar.detach().numpy()),
        rtol=1e-2,
    )
    small = (tmp_path / "h.safetensors").stat().st_size
    _save_default(tmp_path / "f.safetensors", storage="float32")
    assert small < 0.7 * (tmp_path / "f.safetensors").stat().st_size


def test_flipped_byte_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "m.safetensors"
    _save_default(path)
    blob = bytearray(path.read_bytes())
    blob[-11] ^= 0x01  # inside the last tensor's data
    path.write_bytes(bytes(blob))
    with pytest.raises(ModelFileError, match="hash mismatch") as err:
        load_weights(path)
    assert "\n" not in str(err.value)


def test_wrong_rate_window_and_shape_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "m.safetensors"
    _save_default(path)
    with pytest.raises(ModelFileError, match="rate_hz is 100 Hz, but 200 Hz"):
        SpeedEstimator.load(path, expected_rate_hz=200.0)
    with pytest.raises(ModelFileError, match="window_s is 2 s, but 1 s"):
        SpeedEstimator.load(path, expected_window_s=1.0)
    # Metadata claiming a wider network than the stored weights (hash of the weights still valid).
    bad = tmp_path / "shape.safetensors"
    net = DefaultSpeedNet(DefaultSpeedNetConfig(**HYPER, normalization=NORM))
    meta = save_model(
        bad,
        net,
        architecture="default",
        hyperparameters=HYPER,
        window_s=2.0,
        rate_hz=100.0,
        normalization=NORM,
    )
    blob = bad.read_bytes()
    (n,) = struct.unpack("<Q", blob[:8])
    header = json.loads(blob[8 : 8 + n])
    inner = json.loads(header["__metadata__"]["deep_speed_ins"])
    inner["architecture"]["hyperparameters"]["width"] = 24
    header["__metadata__"]["deep_speed_ins"] = json.dumps(inner)
    new_header = json.dumps(header).encode()
    new_header += b" " * (-len(new_header) % 8)
    bad.write_bytes(struct.pack("<Q", len(new_header)) + new_header + blob[8 + n :])
    assert read_metadata(bad)["weights_sha256"] == meta["weights_sha256"]
    with pytest.raises(ModelFileError, match="shape mismatch"):
        load_weights(bad)


def test_integer_weights_are_refused_even_when_signed(tmp_path: Path) -> None:
    """A tensor of the right name and shape but an integer dtype, with a matching hash, is refused."""
    from safetensors.numpy import load as st_load
    from safetensors.numpy import save as st_save

    path = tmp_path / "m.safetensors"
    _save_default(path)
    blob = path.read_bytes()
    (n,) = struct.unpack("<Q", blob[:8])
    header = json.loads(blob[8 : 8 + n])
    tensors = dict(st_load(blob))
    tensors["fc1.bias"] = np.zeros(tensors["fc1.bias"].shape, dtype=np.int64)
    inner = json.loads(header["__metadata__"]["deep_speed_ins"])
    inner["weights_sha256"] = weights_sha256(tensors)
    path.write_bytes(st_save(tensors, metadata={"deep_speed_ins": json.dumps(inner)}))
    with pytest.raises(ModelFileError, match=r"not floating point \(fc1.bias\)"):
        load_weights(path)


def test_pickle_and_garbage_are_refused_without_unpickling(tmp_path: Path) -> None:
    marker = tmp_path / "unpickled"

    class Boom:
        def __reduce__(self) -> tuple[object, tuple[str]]:
            return (Path.touch, (str(marker),))

    pkl = tmp_path / "model.pt"
    pkl.write_bytes(pickle.dumps({"state": Boom()}))
    with pytest.raises(ModelFileError, match="not a safetensors"):
        load_weights(pkl)
    torch.save({"w": torch.zeros(3)}, tmp_path / "torch.pt")
    with pytest.raises(ModelFileError, match="not a safetensors"):
        load_weights(tmp_path / "torch.pt")
    assert not marker.exists()
    (tmp_path / "short").write_bytes(b"abc")
    with pytest.raises(ModelFileError):
        load_weights(tmp_path / "short")
    with pytest.raises(ModelFileError, match="cannot read"):
        load_weights(tmp_path / "missing.safetensors")


def test_plain_safetensors_without_metadata_is_refused(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(ModelFileError, match="without 'deep_speed_ins' metadata"):
        load_weights(tmp_path / "plain.safetensors")


def test_hash_definition_depends_on_names_dtypes_shapes_and_bytes() -> None:
    z, o = np.zeros((2, 3), np.float32), np.ones(4, np.float32)
    h = weights_sha256({"a": z, "b": o})
    assert h == weights_sha256({"b": o, "a": z})
    assert h != weights_sha256({"a": z.reshape(3, 2), "b": o})
    assert h != weights_sha256({"a": z.astype(np.float16), "b": o})
    assert h != weights_sha256({"c": z, "b": o})
    assert h != weights_sha256({"a": z, "b": np.array([1.0, 1.0, 1.0, 2.0], np.float32)})


def test_paper_model_reports_cv_rmse_as_variance(tmp_path: Path) -> None:
    net = PaperSpeedNet()
    path = tmp_path / "p.safetensors"
    save_model(
        path,
        net,
        architecture="paper",
        hyperparameters={"window_samples": 200},
        window_s=2.0,
        rate_hz=100.0,
        extra_metadata={"metrics": {"variance_rmse_mps": 0.25}},
    )
    est = SpeedEstimator.load(path)
    assert not est.provides_components
    assert est.variance_source == "cv_rmse"
    pred = est.predict(_windows(3))
    np.testing.assert_allclose(pred.variance_mps2, 0.0625, rtol=1e-6)
    assert pred.horizontal_mps is None
    assert pred.vertical_variance_mps2 is None
    assert np.all(pred.speed_mps >= 0.0)
    bare = tmp_path / "bare.safetensors"
    save_model(
        bare, net, architecture="paper", hyperparameters={"window_samples": 200}, window_s=2.0, rate_hz=100.0
    )
    with pytest.raises(ModelFileError, match="variance_rmse_mps"):
        SpeedEstimator.load(bare)


def test_predict_validates_input(tmp_path: Path) -> None:
    path = tmp_path / "m.safetensors"
    _save_default(path)
    est = SpeedEstimator.load(path)
    with pytest.raises(ValueError, match=r"\(B, 200, 6\)"):
        est.predict(np.zeros((2, 6, 200), dtype=np.float32))
    with pytest.raises(ValueError, match="at least one"):
        est.predict(np.zeros((0, 200, 6), dtype=np.float32))
    bad = _windows(2)
    bad[0, 3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        est.predict(bad)


def test_default_model_path_search(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    from deep_speed_ins.speed import model_file

    checkout = tmp_path / "checkout" / "models"
    prefix = tmp_path / "prefix"
    monkeypatch.setattr(model_file, "_source_checkout_models", lambda: checkout)
    monkeypatch.setattr(sys, "prefix", str(prefix))
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    with pytest.raises(ModelFileError, match="not found"):
        model_file.default_model_path()
    installed = prefix / "share" / "deep_speed_ins" / "models" / model_file.DEFAULT_MODEL_FILENAME
    installed.parent.mkdir(parents=True)
    installed.write_bytes(b"x")
    assert model_file.default_model_path() == installed
    checkout.mkdir(parents=True)
    (checkout / model_file.DEFAULT_MODEL_FILENAME).write_bytes(b"x")
    assert model_file.default_model_path() == checkout / model_file.DEFAULT_MODEL_FILENAME


def test_predictions_do_not_depend_on_how_windows_are_grouped() -> None:
    """A window's prediction is bit-identical alone, in any batch and at any position (live == offline).

    The numpy forward pass multiplies per window (``speed.forward``); torch's CPU kernels, which it
    replaced, gave a window predicted alone and inside a batch of 40 different last bits, which the
    filter amplifies.
    """
    est = SpeedEstimator.load(
        Path(__file__).resolve().parent.parent / "models" / "speed_cnn_default.safetensors"
    )
    rng = np.random.default_rng(5)
    scale = np.array([0.5, 0.5, 0.5, 2.0, 2.0, 2.0], dtype=np.float32)
    windows = rng.normal(size=(41, est.window_samples, 6)).astype(np.float32) * scale
    windows[..., 5] += np.float32(9.81)
    ref = est.predict(windows)
    assert ref.horizontal_mps is not None
    assert ref.vertical_variance_mps2 is not None
    for n in (1, 2, 15, 16, 17, 33):
        idx = rng.permutation(windows.shape[0])[:n]
        got = est.predict(windows[idx])
        assert np.array_equal(got.speed_mps, ref.speed_mps[idx]), n
        assert np.array_equal(got.variance_mps2, ref.variance_mps2[idx]), n
        assert got.horizontal_mps is not None
        assert got.vertical_variance_mps2 is not None
        assert np.array_equal(got.horizontal_mps, ref.horizontal_mps[idx]), n
        assert np.array_equal(got.vertical_variance_mps2, ref.vertical_variance_mps2[idx]), n
