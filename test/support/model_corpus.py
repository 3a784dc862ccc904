"""Attacked copies of a model file for the fault-tolerance suite.

:func:`model_corpus`: attacked copies of a model file (``models/speed_cnn_default.safetensors``), each a
:class:`~support.corpus_cases.ModelCase` with the phrase its one-line refusal must contain: a pickle
whose unpickling would create a file (:class:`TouchOnUnpickle`, a ``__reduce__`` to
:meth:`pathlib.Path.touch` of a sentinel; never anything destructive), a ``torch.save`` file carrying
the same payload, flipped bytes in the tensor data and in the header, wrong tensor shapes, extra /
missing tensors and non-finite weights (all with a recomputed, valid hash, so that the check itself is
what refuses them), a wrong rate and a wrong window (valid hash), an unsupported format version,
truncated and empty files, and a directory.

Nothing here is random: the same model file gives the same corpus byte for byte.
"""

from __future__ import annotations

import json
import pathlib
import pickle
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

from support.corpus_cases import ModelCase, flip_bit

__all__ = ["TouchOnUnpickle", "model_corpus"]


class TouchOnUnpickle:
    """Pickles to "call ``pathlib.Path.touch(sentinel)``": unpickling it creates an empty file.

    Harmless on purpose (an empty file in a folder the test owns): it shows whether a loader unpickles.
    """

    def __init__(self, sentinel: Path) -> None:
        self.sentinel = Path(sentinel)

    def __reduce__(self) -> tuple[Callable[..., Any], tuple[pathlib.Path]]:
        return (pathlib.Path.touch, (self.sentinel,))


def _split_model(blob: bytes) -> tuple[dict[str, Any], bytes]:
    (n,) = struct.unpack_from("<Q", blob, 0)
    return json.loads(blob[8 : 8 + n]), blob[8 + n :]


def _join_model(header: dict[str, Any], body: bytes) -> bytes:
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)
    return struct.pack("<Q", len(raw)) + raw + body


def _rewritten(blob: bytes, change: Callable[[dict[str, Any]], None]) -> bytes:
    """The model file with its ``deep_speed_ins`` metadata changed (tensors and hash untouched)."""
    header, body = _split_model(blob)
    inner = json.loads(header["__metadata__"]["deep_speed_ins"])
    change(inner)
    header["__metadata__"]["deep_speed_ins"] = json.dumps(inner, sort_keys=True)
    return _join_model(header, body)


def _retensored(blob: bytes, change: Callable[[dict[str, Any]], None]) -> bytes:
    """The model file with its tensors changed and the hash recomputed, so the hash stays valid."""
    import torch
    from safetensors.torch import load as st_load
    from safetensors.torch import save as st_save

    from deep_speed_ins.speed.model_file import METADATA_KEY, weights_sha256

    header, _ = _split_model(blob)
    tensors: dict[str, torch.Tensor] = dict(st_load(blob))
    change(tensors)
    inner = json.loads(header["__metadata__"][METADATA_KEY])
    inner["weights_sha256"] = weights_sha256({k: t.numpy() for k, t in tensors.items()})
    return bytes(st_save(tensors, metadata={METADATA_KEY: json.dumps(inner, sort_keys=True)}))


def model_corpus(model: str | Path, root: str | Path, sentinel: str | Path) -> list[ModelCase]:
    """Attacked copies of the model file ``model`` under ``root``; ``sentinel`` is the file the pickle
    payloads would create (it must not exist afterwards)."""
    import torch

    src, out, mark = Path(model), Path(root), Path(sentinel)
    out.mkdir(parents=True, exist_ok=True)
    blob = src.read_bytes()
    header, body = _split_model(blob)
    header_len = len(blob) - len(body) - 8
    cases: list[ModelCase] = []

    def add(name: str, fault_class: str, data: bytes | None, message: str, detail: str) -> None:
        path = out / name
        if data is None:
            path.mkdir()
        else:
            path.write_bytes(data)
        cases.append(ModelCase(name, fault_class, path, message, detail))

    payload = {"state_dict": TouchOnUnpickle(mark)}
    add(
        "pickle.pt",
        "pickle that would create a file",
        pickle.dumps(payload),
        "not a safetensors",
        "__reduce__ -> Path.touch",
    )
    add(
        "pickle_named.safetensors",
        "pickle that would create a file",
        pickle.dumps(payload, protocol=2),
        "not a safetensors",
        "same payload, protocol 2, a .safetensors name",
    )
    saved = out / "torch_save.pt"
    torch.save(payload, saved)
    cases.append(
        ModelCase(saved.name, "torch.save file (pickle inside)", saved, "not a safetensors", "torch.save zip")
    )
    first = min((v["data_offsets"][0], k) for k, v in header.items() if k != "__metadata__")[1]
    start = 8 + header_len + int(header[first]["data_offsets"][0])
    add(
        "flipped_tensor_byte.safetensors",
        "flipped byte in tensor data",
        flip_bit(blob, start + 3, 2),
        "hash mismatch",
        "first tensor, byte 3",
    )
    add(
        "flipped_last_byte.safetensors",
        "flipped byte in tensor data",
        flip_bit(blob, len(blob) - 1, 7),
        "hash mismatch",
        "last byte",
    )
    digest_at = blob.index(b"weights_sha256") + len("weights_sha256") + 6
    add(
        "flipped_hash_char.safetensors",
        "flipped byte in the header",
        flip_bit(blob, digest_at, 0),
        "hash mismatch",
        "a hex digit of the recorded hash",
    )
    add(
        "flipped_header_length.safetensors",
        "flipped byte in the header",
        flip_bit(blob, 5, 1),
        "bad header length",
        "header length field",
    )
    add(
        "flipped_header_brace.safetensors",
        "flipped byte in the header",
        flip_bit(blob, 8, 2),
        "header is not JSON",
        "the opening brace",
    )
    offsets_at = blob.index(b'"data_offsets"') + len('"data_offsets":[')
    add(
        "flipped_data_offset.safetensors",
        "flipped byte in the header",
        flip_bit(blob, offsets_at, 3),
        "safetensors",
        "a digit of a tensor's data offsets",
    )

    def widen(tensors: dict[str, torch.Tensor]) -> None:
        name = sorted(tensors)[-1]
        t = tensors[name]
        tensors[name] = torch.cat([t.reshape(-1), t.reshape(-1)[:1]]).contiguous()

    def transpose(tensors: dict[str, torch.Tensor]) -> None:
        name = next(
            k for k in sorted(tensors) if tensors[k].ndim >= 2 and tensors[k].shape[0] != tensors[k].shape[1]
        )
        tensors[name] = tensors[name].transpose(0, 1).contiguous()

    def extra(tensors: dict[str, torch.Tensor]) -> None:
        tensors["backdoor.weight"] = torch.zeros(4, dtype=torch.float16)

    def missing(tensors: dict[str, torch.Tensor]) -> None:
        del tensors[sorted(tensors)[0]]

    def non_finite(tensors: dict[str, torch.Tensor]) -> None:
        name = next(k for k in sorted(tensors) if tensors[k].is_floating_point())
        t = tensors[name].clone()
        t.reshape(-1)[0] = float("nan")
        tensors[name] = t

    add(
        "wrong_shape_flat.safetensors",
        "wrong tensor shapes (valid hash)",
        _retensored(blob, widen),
        "shape mismatch",
        "a tensor one element longer",
    )
    add(
        "wrong_shape_transposed.safetensors",
        "wrong tensor shapes (valid hash)",
        _retensored(blob, transpose),
        "shape mismatch",
        "a tensor transposed",
    )
    add(
        "extra_tensor.safetensors",
        "extra or missing tensors (valid hash)",
        _retensored(blob, extra),
        "unexpected ['backdoor.weight']",
        "one more tensor",
    )
    add(
        "missing_tensor.safetensors",
        "extra or missing tensors (valid hash)",
        _retensored(blob, missing),
        "do not fit the architecture",
        "one tensor fewer",
    )
    add(
        "nan_weight.safetensors",
        "non-finite weights (valid hash)",
        _retensored(blob, non_finite),
        "not finite",
        "a NaN weight",
    )

    def rate(meta: dict[str, Any]) -> None:
        meta["rate_hz"] = 200.0
        meta["window_samples"] = round(meta["window_s"] * 200.0)

    def window(meta: dict[str, Any]) -> None:
        meta["window_s"] = 1.0
        meta["window_samples"] = round(meta["rate_hz"] * 1.0)

    def version(meta: dict[str, Any]) -> None:
        meta["format_version"] = 2

    def samples(meta: dict[str, Any]) -> None:
        meta["window_samples"] = int(meta["window_samples"]) + 1

    add(
        "wrong_rate.safetensors",
        "wrong rate or window in the metadata (valid hash)",
        _rewritten(blob, rate),
        "rate_hz is 200 Hz, but 100 Hz is expected",
        "rate_hz 200",
    )
    add(
        "wrong_window.safetensors",
        "wrong rate or window in the metadata (valid hash)",
        _rewritten(blob, window),
        "window_s is 1 s, but 2 s is expected",
        "window_s 1",
    )
    add(
        "inconsistent_window_samples.safetensors",
        "wrong rate or window in the metadata (valid hash)",
        _rewritten(blob, samples),
        "window_samples",
        "window_samples != window_s * rate_hz",
    )
    add(
        "format_version_2.safetensors",
        "unsupported format version",
        _rewritten(blob, version),
        "format 2 is not supported",
        "format_version 2",
    )
    for name, cut, message in (
        ("truncated_length.safetensors", 5, "only 5 bytes"),
        ("truncated_header.safetensors", 8 + header_len // 2, "bad header length"),
        ("truncated_data.safetensors", 8 + header_len + len(body) // 2, "unreadable safetensors data"),
        ("truncated_last_byte.safetensors", len(blob) - 1, "unreadable safetensors data"),
    ):
        add(name, "truncated file", blob[:cut], message, f"cut at byte {cut} of {len(blob)}")
    add("empty.safetensors", "empty file", b"", "only 0 bytes", "0 B")
    add("directory.safetensors", "a directory instead of a file", None, "cannot read model file", "a folder")
    return cases
