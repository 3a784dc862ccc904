"""``deep-speed-ins play``: publish a bag's messages with rclpy (the pip path's ``ros2 bag play``).

Messages are published as the bag's serialised CDR bytes (``Publisher.publish`` takes ``bytes`` in
Jazzy, so nothing is deserialised), in log-time order, paced by the log times divided by ``--rate``
(behind schedule, after the player was starved on a busy machine, they catch up at no more than
``MAX_MESSAGES_PER_S``; nothing is dropped). A burst at full speed loses samples on the way to
best-effort subscribers even with deep queues: measured on loopback, 5000 IMU messages back to back
into two best-effort subscribers (depth 10000, another process) lost 293 and 117 (Fast DDS reported
them as ``message_lost``), the same paced at 10 000/s none. ``--clock`` also publishes
``rosgraph_msgs/Clock`` on ``/clock`` at the given wall rate with the current playback time, for nodes
running with ``use_sim_time``. ``--loop`` plays the bag again and again (its stamps jump back each time:
the nodes reset). Publishers are reliable with a deep queue (compatible with best-effort subscribers);
``--wait-for-subscribers`` waits (up to that many seconds) until every topic has ``--subscribers``
subscribers (default 1; ``--subscribers TOPIC=N`` for one topic; name the topics that have any with
``--topics``: a topic nobody subscribes makes it wait the whole timeout, and with two nodes on ``/imu``
one subscriber is not enough) and
``--delay`` then waits a little longer (a best-effort subscriber may miss the first samples after it
is discovered).

After the last message, play waits (up to a second) for reliable subscribers to acknowledge before it
shuts down, so the final messages are not lost at teardown. The bag is read a chunk at a time
(:class:`~deep_speed_ins.bags.stream.BagStream`). rclpy is imported only when the command runs. Ctrl-C
(SIGINT) stops playing and exits 0. A bag that cannot be read, a topic that is not in it or a message
type this ROS environment cannot publish exit 2 with one line.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deep_speed_ins.bags.stream import BagStream
from deep_speed_ins.commands import positive_float
from deep_speed_ins.errors import BagError
from deep_speed_ins.units import NS_PER_S

if TYPE_CHECKING:
    from deep_speed_ins.commands import Subparsers

__all__ = ["CLOCK_TOPIC", "DEFAULT_CLOCK_HZ", "MAX_MESSAGES_PER_S", "message_class", "register", "run"]

CLOCK_TOPIC = "/clock"
DEFAULT_CLOCK_HZ = 40.0
_QUEUE_DEPTH = 1000
_CHUNK = 256
_SLEEP_MAX_S = 0.05
_LINGER_S = 1.0
MAX_MESSAGES_PER_S = 10_000.0
"""Fastest publishing rate, all topics together (catching up, or a high ``--rate``)."""
_MIN_SPACING_S = 1.0 / MAX_MESSAGES_PER_S


def register(subparsers: Subparsers) -> None:
    """Add the ``play`` parser."""
    parser = subparsers.add_parser(
        "play",
        help="publish a bag's messages on their topics (rclpy), paced by the log times",
        description=(
            "Publish the messages of a bag (rosbag2 or ROS 1) on their topics with rclpy, "
            "paced by the bag's log times "
            "scaled by --rate, optionally with /clock for use_sim_time. Ctrl-C stops (exit 0)."
        ),
    )
    parser.add_argument(
        "input", type=Path, metavar="IN", help="bag (rosbag2 directory, .mcap or .db3, or ROS 1 .bag)"
    )
    parser.add_argument("--rate", type=positive_float, default=1.0, help="playback speed factor (default 1)")
    parser.add_argument("--loop", action="store_true", help="play again and again until Ctrl-C")
    parser.add_argument(
        "--clock",
        type=positive_float,
        nargs="?",
        const=DEFAULT_CLOCK_HZ,
        default=None,
        metavar="HZ",
        help=f"publish {CLOCK_TOPIC} at HZ of wall time (default {DEFAULT_CLOCK_HZ:g} when given)",
    )
    parser.add_argument("--topics", nargs="+", metavar="T", default=None, help="play only these topics")
    parser.add_argument(
        "--wait-for-subscribers",
        type=float,
        default=0.0,
        metavar="S",
        help="before playing, wait up to S seconds until every topic has a subscriber (default 0)",
    )
    parser.add_argument(
        "--subscribers",
        type=_subscriber_count,
        action="append",
        default=[],
        metavar="N|TOPIC=N",
        help="with --wait-for-subscribers: the subscribers every topic must have (default 1); TOPIC=N "
        "sets one topic's (repeatable)",
    )
    parser.add_argument(
        "--delay",
        type=float,
        default=0.0,
        metavar="S",
        help="wait S seconds (wall) before the first message, after the subscribers (default 0)",
    )
    parser.add_argument("--quiet", action="store_true", help="print nothing but errors")
    parser.set_defaults(func=_main)


def _subscriber_count(text: str) -> tuple[str | None, int]:
    """``N`` (every topic) or ``TOPIC=N``, N >= 1."""
    topic, _, count = text.rpartition("=")
    try:
        n = int(count)
    except ValueError:
        n = 0
    if n < 1 or (topic == "" and "=" in text):
        raise argparse.ArgumentTypeError(f"expected N or TOPIC=N with N >= 1, got {text!r}")
    return (topic or None, n)


def _main(args: argparse.Namespace) -> int:
    default = 1
    per_topic: dict[str, int] = {}
    for topic, n in args.subscribers:
        if topic is None:
            default = n
        else:
            per_topic[topic] = n
    return run(
        Path(args.input),
        rate=float(args.rate),
        loop=bool(args.loop),
        clock_hz=None if args.clock is None else float(args.clock),
        topics=None if args.topics is None else [str(t) for t in args.topics],
        wait_for_subscribers_s=max(0.0, float(args.wait_for_subscribers)),
        subscribers=default,
        topic_subscribers=per_topic,
        delay_s=max(0.0, float(args.delay)),
        quiet=bool(args.quiet),
    )


def message_class(msgtype: str) -> Any:
    """The rclpy message class of ``pkg/msg/Name``; BagError when this environment lacks it."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise BagError(f"cannot publish message type {msgtype!r}: not a pkg/msg/Name type")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError) as err:
        raise BagError(
            f"cannot publish message type {msgtype}: it is not available in this ROS environment"
        ) from err


def _resolve(bag: Path, topics: Sequence[str] | None) -> tuple[dict[str, str], list[str]]:
    """Topic -> type to play, and warnings about topics skipped."""
    with BagStream(bag) as probe:
        types = {t.name: t.msgtype for t in probe.topics}
    warnings: list[str] = []
    if topics is not None:
        missing = [t for t in topics if t not in types]
        if missing:
            have = ", ".join(sorted(types)) or "none"
            raise BagError(f"bag {bag} has no topic {', '.join(missing)} (topics: {have})")
        chosen = {t: types[t] for t in topics}
        for msgtype in chosen.values():
            message_class(msgtype)
        return chosen, warnings
    chosen = {}
    for name, msgtype in sorted(types.items()):
        try:
            message_class(msgtype)
        except BagError as err:
            warnings.append(f"skipping {name}: {err}")
            continue
        chosen[name] = msgtype
    if not chosen:
        raise BagError(f"bag {bag} has no topic this ROS environment can publish")
    return chosen, warnings


def run(
    bag: Path,
    *,
    rate: float = 1.0,
    loop: bool = False,
    clock_hz: float | None = None,
    topics: Sequence[str] | None = None,
    wait_for_subscribers_s: float = 0.0,
    subscribers: int = 1,
    delay_s: float = 0.0,
    quiet: bool = False,
    topic_subscribers: dict[str, int] | None = None,
) -> int:
    """Play ``bag`` (module docstring); returns 0 (also after Ctrl-C). ``topic_subscribers``: the
    subscribers to wait for on those topics (others: ``subscribers``)."""
    chosen, warnings = _resolve(bag, topics)
    for line in warnings:
        print(f"deep-speed-ins play: warning: {line}", file=sys.stderr)
    import rclpy  # noqa: PLC0415  (only this command needs ROS)
    from rosgraph_msgs.msg import Clock  # noqa: PLC0415

    rclpy.init()
    node = rclpy.create_node("deep_speed_ins_play")
    published: dict[str, int] = dict.fromkeys(chosen, 0)
    passes = 0
    wall_start = time.monotonic()
    try:
        # A depth alone is KEEP_LAST, RELIABLE, VOLATILE: compatible with best-effort subscribers too.
        pubs = {
            name: node.create_publisher(message_class(kind), name, _QUEUE_DEPTH)
            for name, kind in chosen.items()
        }
        clock_pub = node.create_publisher(Clock, CLOCK_TOPIC, 10) if clock_hz is not None else None
        wanted = {name: (topic_subscribers or {}).get(name, subscribers) for name in pubs}
        _wait_for_subscribers(pubs, wait_for_subscribers_s, wanted)
        time.sleep(delay_s)  # discovery done, let new subscribers settle (best effort drops early samples)
        while True:
            passes += 1
            _play_once(
                bag=bag,
                chosen=chosen,
                pubs=pubs,
                published=published,
                rate=rate,
                clock_pub=clock_pub,
                clock_hz=clock_hz,
                clock_type=Clock,
            )
            if not loop:
                break
        _linger(pubs)
    except KeyboardInterrupt:
        pass
    except Exception:
        # rclpy's own SIGINT handler shuts the context down; a publish racing it raises RCLError
        # ("publisher's context is invalid") instead of KeyboardInterrupt: that is the same stop.
        if node.context.ok():
            raise
    finally:
        node.destroy_node()  # type: ignore[no-untyped-call]
        rclpy.utilities.try_shutdown()
    if not quiet:
        counts = ", ".join(f"{t} {n}" for t, n in sorted(published.items()))
        print(
            f"Played {bag} ({passes} pass{'es' if passes != 1 else ''}, rate {rate:g}) in "
            f"{time.monotonic() - wall_start:.1f} s: {counts}."
        )
    return 0


def _linger(pubs: dict[str, Any]) -> None:
    """Before shutting down: let reliable subscribers acknowledge and best-effort ones receive the last
    messages (destroying the publisher at once can drop samples still in flight)."""
    from rclpy.duration import Duration  # noqa: PLC0415

    for pub in pubs.values():
        pub.wait_for_all_acked(Duration(seconds=_LINGER_S))
    time.sleep(_LINGER_S / 2)


def _wait_for_subscribers(pubs: dict[str, Any], timeout_s: float, subscribers: dict[str, int]) -> None:
    deadline = time.monotonic() + timeout_s

    def missing() -> bool:
        return any(p.get_subscription_count() < subscribers[name] for name, p in pubs.items())

    while time.monotonic() < deadline and missing():
        time.sleep(0.02)


def _play_once(
    *,
    bag: Path,
    chosen: dict[str, str],
    pubs: dict[str, Any],
    published: dict[str, int],
    rate: float,
    clock_pub: Any,
    clock_hz: float | None,
    clock_type: Any,
) -> None:
    """One pass over the bag, paced by log time / rate, /clock at ``clock_hz`` of wall time."""
    clock_period_s = 1.0 / clock_hz if clock_hz is not None else 0.0
    with BagStream(bag, topics=set(chosen)) as stream:
        t0_bag: int | None = None
        t0_wall = time.monotonic()
        next_clock = t0_wall
        last_sent = -math.inf
        for chunk in stream.chunks(_CHUNK):
            for msg in chunk:
                if t0_bag is None:
                    t0_bag = msg.log_ns
                    t0_wall = time.monotonic()
                    next_clock = t0_wall
                # Never a burst: behind schedule, at most MAX_MESSAGES_PER_S (see the module docstring).
                target = max(t0_wall + (msg.log_ns - t0_bag) / NS_PER_S / rate, last_sent + _MIN_SPACING_S)
                while True:
                    now = time.monotonic()
                    if clock_pub is not None and now >= next_clock:
                        played_ns = t0_bag + round((now - t0_wall) * rate * NS_PER_S)
                        clock = clock_type()
                        clock.clock.sec, clock.clock.nanosec = divmod(min(played_ns, msg.log_ns), NS_PER_S)
                        clock_pub.publish(clock)
                        next_clock += clock_period_s
                        if next_clock < now:  # fell behind (a busy machine): no burst of clocks
                            next_clock = now + clock_period_s
                    if now >= target:
                        break
                    wake = target if clock_pub is None else min(target, next_clock)
                    time.sleep(min(max(0.0, wake - now), _SLEEP_MAX_S))
                pubs[msg.topic].publish(bytes(msg.data))
                last_sent = time.monotonic()
                published[msg.topic] += 1
        if stream.damage is not None:
            raise BagError(stream.damage)
