"""Smoothing of a recorded IMU pass with window speeds, ZUPTs and position fixes: the fix-point experiment.

:func:`smooth` takes a forward pass of the :class:`~deep_speed_ins.ekf.filter.InsEkf` (a
:class:`~deep_speed_ins.ekf.records.ForwardPass`: its record's states are the ``filtered_*`` fields and
the starting point; the evaluation makes it through the odometry pipeline of replay and ``ekf_node``,
:func:`deep_speed_ins.evaluation.forward.forward_pass`), then smooths with one of two methods:

``batch`` (default): the maximum a-posteriori trajectory of the filter's measurement model, a
nonlinear least-squares problem solved by Levenberg-Marquardt over a factor graph (gtsam 4.3,
imported lazily). Nodes (pose, velocity, IMU bias) sit at every clone instant (absolute-time multiples
of ``clone_interval_s``), at the first and last sample, at the sample of every applied position fix,
on both sides of every input gap and at the first and last sample of every run of still samples.
Factors:

* between consecutive nodes, a ``CombinedImuFactor``: the preintegrated midpoint samples (the mean of
  two consecutive samples, as the filter's mechanization) with the filter's noise densities and bias
  random walks, gravity ``[0, 0, -gravity_mps2]`` (ENU); across a gap, the filter's gap model (state
  kept, covariance grown by ``gap_*_sigma``) instead;
* a prior on the first node: the filter's initial state and 15x15 covariance (its error convention);
* each window speed on the two position nodes of its window, the filter's model exactly
  (:meth:`InsEkf.on_speed`): ``|dp| / W``, or ``[|dp_xy|, |dp_z|] / W`` with both parts,
  ``[|dp|, part] / W`` with one; variances floored at ``speed_variance_min_mps2``; a component whose
  displacement in the forward pass is shorter than ``speed_min_displacement_m`` is left out, as the
  filter does; a speed below ``zupt_speed_threshold_mps`` adds the filter's speed-ZUPT on the end node;
  mode ``constant``: the filter's constant window speed at every clone instant that is not still;
* every position fix the forward filter applied, as a prior on the position of its node;
* ZUPTs: the still detector's decision at each sample is taken from the forward pass; each still
  sample's ``v = 0`` (sigma ``zupt_sigma_mps``) is applied to the nearest node of its still run, i.e.
  ``m`` still samples give that node a velocity prior of sigma ``zupt_sigma_mps / sqrt(m)``.

Exact: every measurement is modelled as in the filter, at the filter's instants, and the problem is
relinearised until convergence (the filter linearises each speed once, about a displacement whose
transverse uncertainty may be comparable to its length). Approximations that remain: a ZUPT acts on
the nearest node's velocity (within a still run, at most a quarter hop away, where the velocity
barely changes), the preintegration integrates the sample means piecewise-constantly (the filter adds
a second-order coning term: 9 mm apart after 9 s of dead reckoning), the filter's variance floors
and ceilings are not modelled and its chi-square gates are replaced by a robust loss (below;
position fixes the filter rejected are left out), the near-zero rule is decided once on the
filter's track, and the preintegrated IMU increments are corrected for bias changes to first order.

Solving. Levenberg-Marquardt (:func:`_optimize`, QR elimination) from two starts, keeping the lower
cost: the filter run without speeds, and the filter itself. With tight speeds the filter can end up
in another basin (real advio-20 with ground-truth speeds, without the robust loss: 1.22 m path RMSE
from the filter's states, 0.28 m from the first start; on the simulator both starts always agreed).
Both starts begin at the same initial yaw; the fix-point experiment solves again from the solution's
start yaw when it is far from the given one (:mod:`deep_speed_ins.evaluation.fix_point`).
Relinearising is what matters: one Gauss-Newton step from the filter's states, which is what a
linear smoother about the filter's estimates (such as an RTS over the clone-augmented state) can do
at best, gave 0.19 / 0.48 / 0.38 / 0.23 m on the simulated walk / walk_turns / stairs / swing (exact
speeds, seed 0) and 3.07 m on advio-20 with the CNN speeds, against 0.057 / 0.063 / 0.093 / 0.057 m
and 0.32 m converged; the augmented state (15 + 3 x 11 clones) would also need 18 kB per step
(0.7 GB for 400 s) that the filter does not record.

Robust loss. The filter gates speeds and ZUPTs; the smoother puts a Huber loss (``robust_k``,
default :data:`HUBER_K`, on the whitened residual) on them instead, so that a measurement the fixes
contradict loses weight smoothly: the still detector calls most escalator rides still, and the CNN
predicts standing there. Measured over the 19 ADVIO sequences (shipped model, path RMSE pooled
none / constant / CNN): plain least squares 0.83 / 0.80 / 0.80 m, Huber on the speeds only
0.83 / 0.80 / 0.71 m, on speeds and ZUPTs 0.62 / 0.58 / 0.46 m; on the simulator (18 runs) it
changes the mean by at most 1 mm.

Between nodes, every sample's state is the strapdown prediction from the smoothed node (and its bias)
through the samples, corrected towards the next node: the position and velocity mismatch there is
spread by the cubic Hermite basis (the mean of an integrated random walk pinned at both ends), the
attitude mismatch linearly, the biases are interpolated linearly. ``covariance`` is the marginal
covariance of the smoothed node states in the filter's error convention ``[dp, dv, dtheta, dba, dbg]``
(navigation-frame attitude error), interpolated linearly between nodes. Measured on the simulated
swing walk (exact speeds): the samples between nodes are as accurate as the nodes (0.057 m RMSE);
without the correction 0.058 m, a cubic Hermite through the node positions and velocities 0.080 m,
linear interpolation 0.173 m.

Cost: a 400 s recording (40k samples) with a speed every hop takes about 4 s on one core (both
forward passes about half of it), about 360 MB.

``rts`` (kept for comparison): the error-state Rauch-Tung-Striebel recursion of :func:`rts_smooth` over
the 15-dim core of the filter's record::

    C_k   = P_k|k F_k+1^T P_k+1|k^-1
    x_k|N = x_k|k ⊞ C_k (x_k+1|N ⊟ x_k+1|k)
    P_k|N = P_k|k + C_k (P_k+1|N - P_k+1|k) C_k^T

It treats the core as Markov, ignoring the clone cross-covariances, so the information of the speed
updates (which couple the present to past positions) is carried backwards wrongly: the tighter the
speeds, the worse (real advio-20: 4.4 m path RMSE with ground-truth speeds, 0.56 m with the constant
pseudo-speed; the batch smoother: 0.23 m and 0.32 m, 0.28 m with the CNN speeds).

:func:`deep_speed_ins.evaluation.fix_point.reconstruct_path` reproduces the fix-point experiment of
Cortés et al. (MLSP 2018): speeds and position fixes (ground truth every 17 s in the paper), the forward
passes, then :func:`smooth`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.ekf.config import EkfConfig
from deep_speed_ins.ekf.layout import Nominal, boxminus, boxplus
from deep_speed_ins.ekf.records import ForwardPass, ForwardRecord
from deep_speed_ins.ekf.smoother_graph import batch_smooth
from deep_speed_ins.errors import ConfigError

__all__ = ["HUBER_K", "SmoothedTrajectory", "check_options", "rts_smooth", "smooth"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

HUBER_K = 1.345  # the default robust_k: Huber's 95 %-efficiency threshold


@dataclass(frozen=True, eq=False)
class SmoothedTrajectory:
    """Smoothed (and, for comparison, filtered) states at every recorded step.

    t_ns (n,); position_m, velocity_mps, accel_bias_mps2, gyro_bias_rad_s (n, 3); orientation_wxyz
    (n, 4); covariance (n, 15, 15) of the error ``[dp, dv, dtheta, dba, dbg]`` (method ``batch``: the
    nodes' marginal covariances interpolated linearly between nodes; ``rts``: the smoothed core
    covariance); filtered_position_m, filtered_velocity_mps (n, 3) and filtered_orientation_wxyz
    (n, 4) from the forward pass; cost: method ``batch``, the final cost (the factor graph's error, with
    the robust loss) of the solution kept, comparable between runs over the same forward pass; ``rts``:
    NaN.
    """

    t_ns: IntArray
    position_m: FloatArray
    velocity_mps: FloatArray
    orientation_wxyz: FloatArray
    accel_bias_mps2: FloatArray
    gyro_bias_rad_s: FloatArray
    covariance: FloatArray
    filtered_position_m: FloatArray
    filtered_velocity_mps: FloatArray
    filtered_orientation_wxyz: FloatArray
    cost: float = math.nan


def _trajectory(
    t_ns: IntArray, xs: FloatArray, cov: FloatArray, x_post: FloatArray, cost: float = math.nan
) -> SmoothedTrajectory:
    """Smoothed states ``xs`` (n, 16) and error covariances ``cov`` (n, 15, 15) with the forward pass's
    posteriors ``x_post`` (n, 16) as a :class:`SmoothedTrajectory`."""
    return SmoothedTrajectory(
        t_ns=t_ns,
        position_m=xs[:, Nominal.POSITION].copy(),
        velocity_mps=xs[:, Nominal.VELOCITY].copy(),
        orientation_wxyz=xs[:, Nominal.ORIENTATION].copy(),
        accel_bias_mps2=xs[:, Nominal.ACCEL_BIAS].copy(),
        gyro_bias_rad_s=xs[:, Nominal.GYRO_BIAS].copy(),
        covariance=cov,
        filtered_position_m=x_post[:, Nominal.POSITION].copy(),
        filtered_velocity_mps=x_post[:, Nominal.VELOCITY].copy(),
        filtered_orientation_wxyz=x_post[:, Nominal.ORIENTATION].copy(),
        cost=cost,
    )


def rts_smooth(record: ForwardRecord) -> SmoothedTrajectory:
    """Approximate error-state RTS smoothing of the 15-dim core over ``record`` (module docstring).

    Raises:
        ConfigError: for an empty record.
    """
    n = len(record)
    if n == 0:
        raise ConfigError("rts_smooth: the record is empty (was the filter initialised?)")
    x_post = record.x_post
    x_prior = record.x_prior
    xs = np.empty_like(x_post)
    ps = np.empty((n, 15, 15))
    xs[-1] = x_post[-1]
    ps[-1] = record.posterior_covariance(n - 1)
    for k in range(n - 2, -1, -1):
        p_post = record.posterior_covariance(k)
        p_prior = record.prior_covariance(k + 1)
        F = record.transition(k + 1)
        # C = P_post F^T P_prior^-1, from P_prior C^T = F P_post (P_prior symmetric positive definite)
        C = np.linalg.solve(p_prior, F @ p_post).T
        dx = boxminus(xs[k + 1], x_prior[k + 1])
        xs[k] = boxplus(x_post[k], C @ dx)
        pk = p_post + C @ (ps[k + 1] - p_prior) @ C.T
        ps[k] = 0.5 * (pk + pk.T)
    return _trajectory(record.t_ns, xs, ps, x_post)


def check_options(method: str, robust_k: float | None) -> None:
    """Validate :func:`smooth`'s ``method`` and ``robust_k`` (callers check before their forward passes).

    Raises:
        ConfigError: for an unknown method or a ``robust_k`` that is not positive.
    """
    if method not in ("batch", "rts"):
        raise ConfigError(f"method must be batch or rts, got {method!r}")
    if robust_k is not None and not (math.isfinite(robust_k) and robust_k > 0.0):
        raise ConfigError(f"robust_k must be positive or None, got {robust_k!r}")


def smooth(
    fw: ForwardPass,
    config: EkfConfig,
    *,
    method: Literal["batch", "rts"] = "batch",
    robust_k: float | None = HUBER_K,
    other_starts: Sequence[FloatArray] = (),
    filter_start: bool = True,
) -> SmoothedTrajectory:
    """Smooth the forward pass ``fw`` of the filter ``config`` (module docstring).

    Args:
        fw: the forward pass (the filter's record, every step's IMU sample and still decision, the
            fixes it applied, the speeds it was given).
        config: the filter that made it.
        method: ``batch`` (the exact smoother) or ``rts`` (the approximate core RTS).
        robust_k: method ``batch``: Huber threshold (whitened residual norm) on the measurements the
            filter gates: speeds, speed-ZUPTs and ZUPTs (default :data:`HUBER_K`); None for plain
            least squares.
        other_starts: method ``batch``: further starting trajectories (n, 16) for Levenberg-Marquardt,
            tried before the filter's own states (the one with the lower cost is kept), e.g. the
            filter run without speeds (:func:`deep_speed_ins.evaluation.fix_point.reconstruct_path`).
        filter_start: method ``batch``: whether the filter's own states are a start too (False for a
            second solve over the same pass whose first solve already started there).

    Returns:
        The smoothed trajectory, one row per record step.

    Raises:
        ConfigError: for bad options or an empty forward pass.
    """
    check_options(method, robust_k)
    if len(fw.record) == 0:
        raise ConfigError("smooth: the forward pass is empty (was the filter initialised?)")
    if method == "rts":
        return rts_smooth(fw.record)
    starts = [*other_starts, fw.record.x_post] if filter_start else list(other_starts)
    if not starts:
        raise ConfigError("smooth: no start for the batch smoother (filter_start=False, no other_starts)")
    xs, cov, cost = batch_smooth(fw, config, robust_k, starts)
    return _trajectory(fw.record.t_ns, xs, cov, fw.record.x_post, cost)
