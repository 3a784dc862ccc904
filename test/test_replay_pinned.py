"""Replay output pinned byte for byte: the demo walk and an imported ADVIO sequence, replayed with the
shipped model (``speed_mode`` cnn) and with the constant pseudo-speed, must write exactly the messages
they wrote when the pins were taken. A refactor that moves code must leave these digests alone; a change
that means to alter the filter's output re-pins them and says why in its commit.

The digest covers every message's topic, receive stamp and serialized bytes (CDR), in bag order, so
container metadata (file names, write times) does not enter it. The pins hold on the x86-64 CPU that
runs this project's CI with the pinned numpy and numba; another CPU family may round differently."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from conftest import shared_data_dir
from rosbags.rosbag2 import Reader

from deep_speed_ins.commands.demo import DEMO_DURATION_S, DEMO_SCENARIO
from deep_speed_ins.data.importers import import_advio
from deep_speed_ins.errors import ModelFileError
from deep_speed_ins.replay.bag_replay import replay_bag
from deep_speed_ins.replay.options import ReplayOptions
from deep_speed_ins.sim.recording_bag import write_recording
from deep_speed_ins.sim.simulator import simulate
from deep_speed_ins.speed.model_file import default_model_path

# One digest per CPU the pins were taken on: numpy's SIMD transcendental functions (the simulator) and
# its BLAS kernels (the model's forward pass) round differently on AVX-512 and AVX2 machines, so the
# same code writes different bytes there. constant: first, the CI machine of the earlier releases and an
# AMD EPYC of family 26 (AVX-512 with BF16/VNNI); second, an AMD EPYC (AVX2), 2026-12-22. cnn: the
# family-26 EPYC, 2026-12-25, when inference moved from torch to numpy (speed.forward): the speeds differ
# from torch's in the last bits, so the cnn pins were retaken (the constant pins, which run no network,
# held); the earlier machines' cnn digests belonged to the torch inference and are gone with it. The cnn
# pins were retaken again on the same machine, 2026-12-25, for the retrained model of the barometer
# release (new weights; these bags have no pressure, so the correction does not enter).
DEMO_PINS = {
    "cnn": ("b0ec11c59f46b824c7cd086c71be0acfae74c22e8ec7412606cac03cbdf37686",),
    "constant": (
        "57301229fe065070d5f53853d61358a5a9338ffb63b24e6243b4bc4e26d299f9",
        "e7f78affbe11cacc774b2c8426161c669a13a14cf18130ac2c1364aae7dbdeff",
    ),
}
ADVIO_SEQUENCE = "advio-05"
ADVIO_PINS = {
    "cnn": ("3f65d6974e18e5e0b99f364a2dca0f6a1062aa99aa936a926b093c1bd8a3e6f9",),
    "constant": ("7a3f39455ccf8c3cf799896088595283a18421c2c2f38c260099a8730b6c2256",),
}


def bag_digest(bag: Path) -> str:
    """SHA-256 over (topic, stamp, serialized bytes) of every message in ``bag``, in bag order."""
    h = hashlib.sha256()
    with Reader(bag) as reader:
        for conn, stamp_ns, raw in reader.messages():
            h.update(conn.topic.encode())
            h.update(int(stamp_ns).to_bytes(8, "little", signed=True))
            h.update(len(raw).to_bytes(8, "little"))
            h.update(bytes(raw))
    return h.hexdigest()


def _require_model() -> None:
    try:
        default_model_path()
    except ModelFileError as err:
        pytest.skip(f"no shipped model: {err}")


@pytest.fixture(scope="module")
def demo_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    bag = tmp_path_factory.mktemp("pinned") / "walk.mcap"
    write_recording(bag, simulate(DEMO_SCENARIO, DEMO_DURATION_S, seed=0), storage="mcap")
    return bag


@pytest.mark.parametrize("mode", sorted(DEMO_PINS))
def test_demo_replay_is_byte_identical_to_its_pin(demo_bag: Path, tmp_path: Path, mode: str) -> None:
    _require_model()
    replay_bag(demo_bag, tmp_path / "out", ReplayOptions(speed_mode=mode))
    assert bag_digest(tmp_path / "out") in DEMO_PINS[mode]


@pytest.fixture(scope="module")
def advio_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    bag = tmp_path_factory.mktemp("pinned") / f"{ADVIO_SEQUENCE}.mcap"
    import_advio(shared_data_dir() / "advio" / ADVIO_SEQUENCE, bag)
    return bag


@pytest.mark.shared_data
@pytest.mark.parametrize("mode", sorted(ADVIO_PINS))
def test_advio_replay_is_byte_identical_to_its_pin(advio_bag: Path, tmp_path: Path, mode: str) -> None:
    _require_model()
    replay_bag(advio_bag, tmp_path / "out", ReplayOptions(speed_mode=mode))
    assert bag_digest(tmp_path / "out") in ADVIO_PINS[mode]
