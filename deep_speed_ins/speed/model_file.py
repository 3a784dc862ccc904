"""Self-describing, hash-verified speed-model files (one ``.safetensors`` file).

Layout: a standard safetensors file whose header metadata holds one key, ``deep_speed_ins``, a JSON
object with (at least) ``format_version``, ``architecture`` (``{"name", "hyperparameters"}``),
``window_s``, ``rate_hz``, ``window_samples``, ``channels`` (order and units), ``normalization``,
``storage_dtype``, ``weights_sha256`` and whatever else the writer adds (training data description,
cross-validation metrics, package version, training command, variance scale). A ``velocity`` model
also carries ``velocity_head`` (:data:`VELOCITY_HEAD`: what the velocity output is, its frame and the
covariance parametrisation) and ``velocity_variance_scale`` ``[horizontal, vertical]``.

``weights_sha256`` is the SHA-256 over the stored tensors in sorted name order; for each tensor it
hashes ``name``, the safetensors dtype string (``"F16"``...), the shape as JSON, each followed by a NUL
byte, then the tensor's raw little-endian bytes. Loading recomputes it and refuses a mismatch.

Loading never unpickles: the header is parsed by hand (8-byte little-endian length + JSON) before
the safetensors library touches the bytes, so a pickle, a truncated file or any other non-safetensors
file is refused with a one-line :class:`~deep_speed_ins.errors.ModelFileError`.

This module imports no torch: :func:`load_weights` gives numpy arrays (what the inference of
:mod:`deep_speed_ins.speed.forward` runs on), and :func:`save_model` only calls the ``state_dict()`` of
the torch module it is given.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from deep_speed_ins import __version__
from deep_speed_ins.errors import ConfigError, ModelFileError
from deep_speed_ins.speed.architecture import (
    ARCHITECTURES,
    ArchitectureConfig,
    Normalization,
    architecture_config,
    parameter_shapes,
)

__all__ = [
    "CHANNELS",
    "DEFAULT_MODEL_FILENAME",
    "DEFAULT_VELOCITY_MODEL_FILENAME",
    "FORMAT_VERSION",
    "METADATA_KEY",
    "VELOCITY_HEAD",
    "ModelWeights",
    "default_model_path",
    "default_velocity_model_path",
    "load_weights",
    "read_metadata",
    "save_model",
    "weights_sha256",
]

METADATA_KEY = "deep_speed_ins"
FORMAT_VERSION = 1
DEFAULT_MODEL_FILENAME = "speed_cnn_default.safetensors"
DEFAULT_VELOCITY_MODEL_FILENAME = "velocity_cnn_default.safetensors"
VELOCITY_HEAD = {
    "output": "mean velocity over the window: (p(t_end) - p(t_start)) / window_s, m/s",
    "frame": "device frame at window end (the IMU frame of the window's last sample, t_end)",
    "covariance": (
        "3x3, m^2/s^2: C_dev = R_dev_G diag(s_h exp(l_h), s_h exp(l_h), s_v exp(l_v)) R_dev_G^T, where G "
        "is the gravity-aligned frame of the window (minimal rotation of the mean de-rotated specific "
        "force to +z), l_h / l_v the predicted horizontal / vertical log-variances and s_h / s_v the "
        "calibrated velocity_variance_scale"
    ),
    "preprocessing": (
        "samples rotated into the device frame at t_end by integrating the window's gyro backwards, "
        "then into G (deep_speed_ins.speed.canonical)"
    ),
}
CHANNELS = [
    {"name": "gx", "unit": "rad/s"},
    {"name": "gy", "unit": "rad/s"},
    {"name": "gz", "unit": "rad/s"},
    {"name": "ax", "unit": "m/s^2", "convention": "specific force incl. gravity, REP-145 (+g up when still)"},
    {"name": "ay", "unit": "m/s^2", "convention": "specific force incl. gravity, REP-145 (+g up when still)"},
    {"name": "az", "unit": "m/s^2", "convention": "specific force incl. gravity, REP-145 (+g up when still)"},
]
_MAX_HEADER_BYTES = 16 * 1024 * 1024
_DTYPES = {"float16": np.float16, "float32": np.float32}
_ST_DTYPE_NAMES = {np.dtype(np.float16): "F16", np.dtype(np.float32): "F32", np.dtype(np.int64): "I64"}
_REQUIRED_KEYS = ("format_version", "architecture", "window_s", "rate_hz", "window_samples", "weights_sha256")


class _StateDictModule(Protocol):
    """What :func:`save_model` needs of a network: a torch ``state_dict()`` (CPU or not)."""

    def state_dict(self) -> Any: ...


@dataclass(frozen=True)
class ModelWeights:
    """A verified model file: its metadata, the built architecture ``config`` and the weights as
    float32 numpy arrays (names and shapes those of :func:`~deep_speed_ins.speed.architecture.
    parameter_shapes`)."""

    metadata: dict[str, Any]
    config: ArchitectureConfig
    arrays: dict[str, NDArray[np.float32]]


def weights_sha256(tensors: Mapping[str, NDArray[Any]]) -> str:
    """SHA-256 (hex) of the arrays ``tensors`` as defined in the module docstring."""
    digest = hashlib.sha256()
    for name in sorted(tensors):
        t = np.ascontiguousarray(tensors[name])
        dtype_name = _ST_DTYPE_NAMES.get(t.dtype)
        if dtype_name is None:
            raise ModelFileError(f"tensor {name!r} has unsupported dtype {t.dtype}")
        digest.update(name.encode("utf-8") + b"\0")
        digest.update(dtype_name.encode("ascii") + b"\0")
        digest.update(json.dumps(list(t.shape)).encode("ascii") + b"\0")
        digest.update(t.astype(t.dtype.newbyteorder("<"), copy=False).tobytes())
    return digest.hexdigest()


def save_model(
    path: str | os.PathLike[str],
    model: _StateDictModule,
    *,
    architecture: str,
    hyperparameters: dict[str, Any],
    window_s: float,
    rate_hz: float,
    normalization: Normalization | None = None,
    storage_dtype: str = "float16",
    extra_metadata: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``model`` (its ``state_dict``) and metadata to ``path``; returns the metadata written.

    ``storage_dtype`` is ``"float16"`` (compact; weights are widened to float32 on load) or
    ``"float32"``. ``extra_metadata`` entries (JSON-serialisable) are merged into the metadata and
    cannot override the keys this function defines.
    """
    if architecture not in ARCHITECTURES:
        raise ConfigError(f"unknown architecture {architecture!r}; expected one of {ARCHITECTURES}")
    if storage_dtype not in _DTYPES:
        raise ConfigError(f"storage_dtype must be one of {sorted(_DTYPES)}, got {storage_dtype!r}")
    window_samples = window_s * rate_hz
    if not math.isfinite(window_samples) or abs(window_samples - round(window_samples)) > 1e-9:
        raise ConfigError(f"window_s * rate_hz must be an integer, got {window_s} * {rate_hz}")
    dtype = _DTYPES[storage_dtype]
    tensors: dict[str, NDArray[Any]] = {}
    for name, t in model.state_dict().items():
        arr = np.asarray(t.detach().cpu().numpy())
        tensors[name] = np.ascontiguousarray(
            arr.astype(dtype) if np.issubdtype(arr.dtype, np.floating) else arr
        )
    metadata: dict[str, Any] = dict(extra_metadata or {})
    metadata.update(
        {
            "format_version": FORMAT_VERSION,
            "architecture": {"name": architecture, "hyperparameters": hyperparameters},
            "window_s": float(window_s),
            "rate_hz": float(rate_hz),
            "window_samples": round(window_samples),
            "channels": CHANNELS,
            "normalization": normalization.as_dict() if normalization is not None else None,
            "storage_dtype": storage_dtype,
            "package_version": __version__,
            "weights_sha256": weights_sha256(tensors),
        }
    )
    if architecture == "velocity":
        metadata["velocity_head"] = VELOCITY_HEAD
    blob = st_save(tensors, metadata={METADATA_KEY: json.dumps(metadata, sort_keys=True)})
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(blob)
    tmp.replace(out)
    return metadata


def _parse_header(blob: bytes, path: Path) -> dict[str, Any]:
    if len(blob) < 8:
        raise ModelFileError(f"{path}: not a safetensors model file (only {len(blob)} bytes)")
    (header_len,) = struct.unpack("<Q", blob[:8])
    if header_len < 2 or header_len > _MAX_HEADER_BYTES or 8 + header_len > len(blob):
        raise ModelFileError(f"{path}: not a safetensors model file (bad header length {header_len})")
    raw = blob[8 : 8 + header_len]
    if raw[:1] != b"{":
        raise ModelFileError(f"{path}: not a safetensors model file (header is not JSON)")
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ModelFileError(f"{path}: not a safetensors model file (header is not JSON: {err})") from err
    if not isinstance(header, dict):
        raise ModelFileError(f"{path}: not a safetensors model file (header is not an object)")
    return header


def _metadata_from_header(header: dict[str, Any], path: Path) -> dict[str, Any]:
    meta_block = header.get("__metadata__")
    if not isinstance(meta_block, dict) or METADATA_KEY not in meta_block:
        raise ModelFileError(f"{path}: safetensors file without {METADATA_KEY!r} metadata")
    try:
        metadata = json.loads(meta_block[METADATA_KEY])
    except (TypeError, json.JSONDecodeError) as err:
        raise ModelFileError(f"{path}: {METADATA_KEY!r} metadata is not valid JSON") from err
    if not isinstance(metadata, dict):
        raise ModelFileError(f"{path}: {METADATA_KEY!r} metadata is not a JSON object")
    missing = [k for k in _REQUIRED_KEYS if k not in metadata]
    if missing:
        raise ModelFileError(f"{path}: model metadata lacks {', '.join(missing)}")
    if metadata["format_version"] != FORMAT_VERSION:
        raise ModelFileError(
            f"{path}: model file format {metadata['format_version']!r} is not supported "
            f"(expected {FORMAT_VERSION})"
        )
    return metadata


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as err:
        raise ModelFileError(f"cannot read model file {path}: {err.strerror or err}") from err


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The metadata of the model file at ``path`` (header only; the weights are not verified)."""
    p = Path(path)
    return _metadata_from_header(_parse_header(_read_bytes(p), p), p)


def _check_expected(metadata: dict[str, Any], path: Path, name: str, expected: float | None) -> None:
    if expected is None:
        return
    actual = float(metadata[name])
    if not math.isclose(actual, float(expected), rel_tol=1e-9, abs_tol=1e-12):
        unit = "s" if name == "window_s" else "Hz"
        raise ModelFileError(
            f"{path}: model {name} is {actual:g} {unit}, but {float(expected):g} {unit} is expected"
        )


def load_weights(
    path: str | os.PathLike[str],
    *,
    expected_window_s: float | None = None,
    expected_rate_hz: float | None = None,
) -> ModelWeights:
    """Load and verify the model file at ``path``; the weights come as float32 numpy arrays.

    Refuses (``ModelFileError``, one line) a missing or non-safetensors file, missing metadata, a hash
    mismatch, non-finite weights, a window length or rate other than the expected ones, an architecture
    that cannot be built, and weights whose names or shapes do not fit the architecture.
    """
    p = Path(path)
    blob = _read_bytes(p)
    metadata = _metadata_from_header(_parse_header(blob, p), p)
    _check_expected(metadata, p, "window_s", expected_window_s)
    _check_expected(metadata, p, "rate_hz", expected_rate_hz)
    window_samples = float(metadata["window_s"]) * float(metadata["rate_hz"])
    if abs(window_samples - int(metadata["window_samples"])) > 1e-6:
        raise ModelFileError(f"{p}: window_samples {metadata['window_samples']} != window_s * rate_hz")
    try:
        tensors = st_load(blob)
    except Exception as err:  # the safetensors parser raises its own error types
        raise ModelFileError(f"{p}: unreadable safetensors data: {str(err).splitlines()[0]}") from err
    digest = weights_sha256(tensors)
    if digest != metadata["weights_sha256"]:
        raise ModelFileError(f"{p}: weights hash mismatch (file is corrupt or was modified)")
    floating = {k: t for k, t in tensors.items() if np.issubdtype(t.dtype, np.floating)}
    non_finite = sorted(k for k, t in floating.items() if not np.all(np.isfinite(t)))
    if non_finite:
        raise ModelFileError(f"{p}: weights are not finite (NaN or Inf in {', '.join(non_finite)})")
    arch = metadata["architecture"]
    if not isinstance(arch, dict) or "name" not in arch:
        raise ModelFileError(f"{p}: architecture metadata is malformed")
    norm_dict = metadata.get("normalization")
    try:
        normalization = Normalization(**norm_dict) if isinstance(norm_dict, dict) else None
        config = architecture_config(
            str(arch["name"]), dict(arch.get("hyperparameters") or {}), normalization
        )
    except (ConfigError, TypeError) as err:
        raise ModelFileError(f"{p}: cannot build the stored architecture: {err}") from err
    if int(config.window_samples) != int(metadata["window_samples"]):
        raise ModelFileError(f"{p}: architecture window_samples does not match the metadata")
    expected = parameter_shapes(config)
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise ModelFileError(
            f"{p}: weights do not fit the architecture (missing {missing}, unexpected {unexpected})"
        )
    for name, shape in expected.items():
        if tuple(tensors[name].shape) != shape:
            raise ModelFileError(
                f"{p}: shape mismatch for {name}: file {tuple(tensors[name].shape)}, architecture {shape}"
            )
    if len(floating) != len(tensors):
        odd = sorted(set(tensors) - set(floating))
        raise ModelFileError(f"{p}: weights are not floating point ({', '.join(odd)})")
    arrays = {k: np.ascontiguousarray(t, dtype=np.float32) for k, t in tensors.items()}
    return ModelWeights(metadata=metadata, config=config, arrays=arrays)


def _source_checkout_models() -> Path:
    return Path(__file__).resolve().parents[2] / "models"


def default_model_path(filename: str = DEFAULT_MODEL_FILENAME) -> Path:
    """Path of the shipped default model file (or of another shipped file, ``filename``).

    Looks in, in order: ``models/`` of a source checkout (next to the package folder), the package's
    ament share directory (``ament_index_python``, when importable), ``<sys.prefix>/share/
    deep_speed_ins/models``. Raises ``ModelFileError`` when none holds the file.
    """
    candidates = [_source_checkout_models() / filename]
    try:
        from ament_index_python.packages import (  # noqa: PLC0415  (optional dependency)
            PackageNotFoundError,
            get_package_share_directory,
        )

        try:
            share = Path(get_package_share_directory("deep_speed_ins"))
            candidates.append(share / "models" / filename)
        except (PackageNotFoundError, ValueError, KeyError, OSError):  # OSError: no AMENT_PREFIX_PATH
            pass
    except ImportError:
        pass
    candidates.append(Path(sys.prefix) / "share" / "deep_speed_ins" / "models" / filename)
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    searched = ", ".join(str(c) for c in candidates)
    raise ModelFileError(f"default model {filename} not found (searched {searched})")


def default_velocity_model_path() -> Path:
    """Path of the shipped velocity model file (searched like :func:`default_model_path`)."""
    return default_model_path(DEFAULT_VELOCITY_MODEL_FILENAME)
