"""`gabl replay BAG` / `ros2 run gabl_ros replay BAG`: publish a rosbag2 MCAP with its original timing.

Messages are published as the bag's CDR bytes (no deserialisation), at log time / rate. Images get
sensor-data QoS (best effort) by default; big frames over best effort get fragmented and lost
(docs/ENVIRONMENT), so `--image-qos reliable` is there for 720p and up.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from gabl_core.errors import GablError

from .io import bag_topics, latched_topics, read_raw

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")


@dataclass
class ReplayConfig:
    rate: float = 1.0                  # playback speed factor
    loop: bool = False                 # start again at the end (stamps jump back: the node resets)
    start_offset_s: float = 0.0        # skip this much of the bag's beginning
    topics: list[str] | None = None    # None: all topics
    remap: dict[str, str] = field(default_factory=dict)
    image_qos: str = "best_effort"     # reliability for image topics ("best_effort" = sensor data)
    image_depth: int = 5
    other_depth: int = 10
    wait_subscribers_s: float = 0.0    # wait up to this long for a subscriber on every topic first
    max_messages: int = 0              # 0: no limit


def parse_remap(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        if ":=" not in item:
            raise GablError(f"--remap {item!r} is not FROM:=TO", "write e.g. --remap /camera/image:=/bronchoscope/image_raw")
        a, b = item.split(":=", 1)
        out[a.strip()] = b.strip()
    return out


def replay(bag: str | Path, conf: ReplayConfig, stop=None, log=None) -> dict:
    """Publish `bag` until its end (or `stop` is set). -> {"published", "loops", "seconds"}."""
    from gabl_ros.conversions import msg_class, qos
    from gabl_ros.entry import StopFlag, init_rclpy

    if conf.rate <= 0:
        raise GablError(f"--rate must be > 0, got {conf.rate}", "pass e.g. --rate 1.0")
    topics = bag_topics(bag)
    latched = latched_topics(bag)   # recorded from transient_local publishers: replayed latched too
    wanted = list(topics) if conf.topics is None else conf.topics
    if missing := [t for t in wanted if t not in topics]:
        raise GablError(f"{bag} has no topic {', '.join(missing)} (it has {', '.join(topics)})",
                        "choose --topics the bag has")
    stop = StopFlag() if stop is None else stop
    log = log or (lambda s: print(s, flush=True))
    rclpy = init_rclpy()
    node = rclpy.create_node("gabl_replay")
    pubs = {}
    try:
        for t in wanted:
            msgtype = topics[t][0]
            profile = (qos(conf.image_qos, conf.image_depth) if msgtype in IMAGE_TYPES
                       else qos("reliable", 1, "transient_local") if t in latched
                       else qos("reliable", conf.other_depth))
            try:
                cls = msg_class(msgtype)
            except (ImportError, AttributeError):
                raise GablError(f"{bag}: topic {t} is {msgtype}, whose Python package is not importable here",
                                "source the workspace that builds it, or replay other topics (--topics)") from None
            pubs[t] = node.create_publisher(cls, conf.remap.get(t, t), profile)
        deadline = time.monotonic() + conf.wait_subscribers_s
        while conf.wait_subscribers_s > 0 and time.monotonic() < deadline and not stop:
            if all(p.get_subscription_count() > 0 for p in pubs.values()):
                stop.wait(1.0)  # matching is not symmetric in time: let the subscribers' side match too
                break
            stop.wait(0.05)
        published, loops, t_start = 0, 0, time.monotonic()
        while not stop:
            first_ns, wall0 = None, None
            for topic, _, log_ns, data in read_raw(bag, wanted):
                if first_ns is None:
                    first_ns = log_ns + int(conf.start_offset_s * 1e9)
                last_ns = log_ns
                if log_ns < first_ns:
                    continue
                if wall0 is None:
                    wall0 = time.monotonic()
                delay = wall0 + (log_ns - first_ns) / 1e9 / conf.rate - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
                pubs[topic].publish(data)
                published += 1
                if conf.max_messages and published >= conf.max_messages:
                    stop.event.set()
                    break
            loops += 1
            if first_ns is not None and wall0 is None and not stop:   # every message before the offset
                length_s = (last_ns - first_ns) / 1e9 + conf.start_offset_s
                raise GablError(f"--start-offset {conf.start_offset_s:g} s is past the end of {bag} "
                                f"({length_s:.1f} s long)", "pass a smaller offset")
            if not conf.loop or first_ns is None:
                break
        seconds = time.monotonic() - t_start
        from rclpy.duration import Duration
        for p in pubs.values():   # reliable subscribers get the last messages before we leave
            p.wait_for_all_acked(Duration(seconds=2.0))
        log(f"replay: published {published} messages in {seconds:.1f} s ({loops} pass{'es' if loops != 1 else ''})")
        return {"published": published, "loops": loops, "seconds": seconds}
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("bag", help="rosbag2 folder (or its .mcap file)")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    p.add_argument("--loop", action="store_true", help="start again at the end")
    p.add_argument("--start-offset", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    p.add_argument("--topics", nargs="+", help="publish only these topics (default: all)")
    p.add_argument("--remap", action="append", default=[], metavar="FROM:=TO", help="rename a topic (repeatable)")
    p.add_argument("--image-qos", choices=("best_effort", "reliable"), default="best_effort",
                   help="image reliability: best_effort = sensor data (default); reliable for large frames")
    p.add_argument("--image-depth", type=int, default=5, help="image publisher queue depth")
    p.add_argument("--wait-subscribers", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds for a subscriber on every topic before starting")
    return p


def main(argv: list[str], prog: str = "gabl replay") -> int:
    a = parser(prog).parse_args(argv)
    conf = ReplayConfig(rate=a.rate, loop=a.loop, start_offset_s=a.start_offset, topics=a.topics,
                        remap=parse_remap(a.remap), image_qos=a.image_qos, image_depth=a.image_depth,
                        wait_subscribers_s=a.wait_subscribers)
    replay(a.bag, conf)
    return 0


def ros_main() -> int:
    from gabl_ros.entry import ros_entry
    return ros_entry(main, "replay")


if __name__ == "__main__":
    sys.exit(ros_main())
