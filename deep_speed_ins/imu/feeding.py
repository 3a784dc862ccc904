"""A whole recording through an :class:`~deep_speed_ins.imu.stream.ImuStream`, a chunk of stamps at a time.

Training data (:mod:`deep_speed_ins.data.datasets`) and the evaluation recordings
(:mod:`deep_speed_ins.evaluation.recordings`) make their grid samples and windows with
:func:`stream_recording`, so both see exactly what the nodes' stream makes of the same IMU.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.imu.stream import ImuSamples, ImuStream

__all__ = ["StreamedRecording", "stream_recording"]

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


class StreamedRecording(NamedTuple):
    """What the stream produced: grid ``samples`` (empty unless it emits samples), ``windows``
    ``(B, N, 6)`` float32 and their ends ``window_end_ns`` ``(B,)`` (empty unless it emits windows)."""

    samples: ImuSamples
    windows: F32
    window_end_ns: I64


def stream_recording(
    stream: ImuStream,
    gyro_t_ns: I64,
    gyro_rad_s: F64,
    accel_t_ns: I64,
    accel: F64,
    *,
    merged: bool,
    chunk_ns: int,
) -> StreamedRecording:
    """Push a recording into ``stream`` in chunks of ``chunk_ns`` of stamps and collect its output.

    Gyro ``(n,)``/``(n, 3)`` and accel ``(m,)``/``(m, 3)``, each sorted by stamp; ``merged``: the same
    instants, pushed as combined samples, else split (per chunk the gyro, then the accelerometer).
    Chunk ``k`` holds the stamps before ``t_first + (k + 1) chunk_ns`` not pushed yet, ``t_first`` the
    first stamp of either.
    """
    t_first = int(min(gyro_t_ns[0], accel_t_ns[0]))
    t_last = int(max(gyro_t_ns[-1], accel_t_ns[-1]))
    t_chunks: list[I64] = []
    g_chunks: list[F64] = []
    a_chunks: list[F64] = []
    w_chunks: list[F32] = []
    e_chunks: list[I64] = []
    g0 = a0 = 0
    for bound in range(t_first + chunk_ns, t_last + chunk_ns + 1, chunk_ns):
        g1 = int(np.searchsorted(gyro_t_ns, bound, side="left"))
        if merged:
            if g1 > g0:
                stream.push_imu_batch(gyro_t_ns[g0:g1], gyro_rad_s[g0:g1], accel[g0:g1])
        else:
            a1 = int(np.searchsorted(accel_t_ns, bound, side="left"))
            if g1 > g0:
                stream.push_gyro_batch(gyro_t_ns[g0:g1], gyro_rad_s[g0:g1])
            if a1 > a0:
                stream.push_accel_batch(accel_t_ns[a0:a1], accel[a0:a1])
            a0 = a1
        g0 = g1
        s = stream.pop_samples()
        if s.t_ns.size:
            t_chunks.append(s.t_ns)
            g_chunks.append(s.gyro_rad_s)
            a_chunks.append(s.accel_mps2)
        popped = stream.pop_windows()
        if popped:
            w_chunks.append(np.stack([w.data for w in popped]).astype(np.float32, copy=False))
            e_chunks.append(np.array([w.t_end_ns for w in popped], dtype=np.int64))
    samples = (
        ImuSamples(np.concatenate(t_chunks), np.concatenate(g_chunks), np.concatenate(a_chunks))
        if t_chunks
        else ImuSamples(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
    )
    n = stream.config.window_samples
    windows = np.concatenate(w_chunks) if w_chunks else np.zeros((0, n, 6), np.float32)
    ends = np.concatenate(e_chunks) if e_chunks else np.zeros(0, np.int64)
    return StreamedRecording(samples, windows, ends)
