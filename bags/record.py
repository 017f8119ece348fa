"""`gabl record TOPIC... --out BAG` / `ros2 run gabl_ros record ...`: record topics to a rosbag2 MCAP.

Subscriptions are raw (CDR bytes straight into the bag, log time = receipt time). The QoS of each
subscription follows its publishers, as rosbag2 does (best effort if any publisher is; transient
local if all are, so latched markers are recorded). On SIGINT / SIGTERM, `--duration` or
`--max-messages`, the bag is closed properly; it only appears under its name once closed.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from gabl_core.errors import GablError

from .io import BagWriter, typestore


def _adapted_qos(node, topic: str, msgtype: str):
    """The QoS the topic's publishers offer (rosbag2's rule), or, with none yet, the type's usual one:
    best effort for images (sensor data), reliable otherwise."""
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from gabl_ros.conversions import IMAGE_TYPES, qos
    infos = node.get_publishers_info_by_topic(topic)
    if not infos:
        return qos("best_effort" if msgtype in IMAGE_TYPES else "reliable", 100)
    rel = "best_effort" if any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos) else "reliable"
    dur = ("transient_local" if all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
           else "volatile")
    return qos(rel, 100, dur)


def _latched(profile) -> bool:
    from rclpy.qos import DurabilityPolicy
    return profile.durability == DurabilityPolicy.TRANSIENT_LOCAL


def record(out: str | Path, topics: list[str], duration_s: float = 0.0, max_messages: int = 0,
           overwrite: bool = False, stop=None, log=None) -> dict:
    """Record `topics` into the bag `out` until stopped. -> {"messages": {topic: n}, "path"}."""
    from gabl_ros.conversions import KNOWN_TOPIC_TYPES, msg_class
    from gabl_ros.entry import StopFlag, init_rclpy

    if not topics:
        raise GablError("no topics to record", "name them, e.g. `record /bronchoscope/pose --out BAG`")
    stop = StopFlag() if stop is None else stop
    log = log or (lambda s: print(s, flush=True))
    counts = {t: 0 for t in topics}
    bag = BagWriter(out, overwrite=overwrite)   # checks the path before anything starts
    rclpy = init_rclpy()
    node = rclpy.create_node("gabl_record")
    subs = {}
    skipped: set[str] = set()   # topics of a type this recorder cannot write: the others go on
    try:
        bag.open()

        def on_msg(topic, msgtype, latched=False):
            def cb(data: bytes):
                if max_messages and sum(counts.values()) >= max_messages:
                    return   # arrived after the limit (the drain below): --max-messages is exact
                bag.write_raw(topic, msgtype, data, time.time_ns(), latched=latched)
                counts[topic] += 1
                if max_messages and sum(counts.values()) >= max_messages:
                    stop.event.set()
            return cb

        def subscribe(t: str, cls, msgtype: str) -> None:
            profile = _adapted_qos(node, t, msgtype)
            subs[t] = (node.create_subscription(cls, t, on_msg(t, msgtype, _latched(profile)), profile, raw=True),
                       cls, msgtype, profile)

        def subscribe_new():
            graph = dict(node.get_topic_names_and_types())
            for t in topics:
                if t in subs or t in skipped:
                    continue
                types = graph.get(t) or ([KNOWN_TOPIC_TYPES[t]] if t in KNOWN_TOPIC_TYPES else [])
                if not types:
                    continue
                msgtype = types[0]
                try:
                    cls = msg_class(msgtype)
                    known = msgtype in typestore().types
                except (ImportError, AttributeError):
                    cls, known = None, False
                if cls is None or not known:
                    skipped.add(t)
                    log(f"record: {t}: cannot record its type {msgtype} (" + ("its Python package is not "
                        "importable here" if cls is None else "not a ROS 2 Jazzy standard message") +
                        "); recording the other topics. Record it with `ros2 bag record -s mcap`")
                    continue
                subscribe(t, cls, msgtype)

        subscribe_new()
        log(f"record: recording {', '.join(topics)} -> {out}")
        t_end = time.monotonic() + duration_s if duration_s > 0 else None
        t_graph = 0.0
        announced: set[str] = set()
        while not stop and (t_end is None or time.monotonic() < t_end):
            rclpy.spin_once(node, timeout_sec=0.05)
            for t in list(subs):   # say when a topic has a source: messages sent before that are not recorded
                if t not in announced and (n := node.count_publishers(t)) > 0:
                    announced.add(t)
                    log(f"record: {t}: {n} publisher(s)")
                    # Subscribed before it had a publisher (a known topic): match what the publishers offer
                    # (a best-effort camera, a latched topic), or nothing, or not the latched message, arrives.
                    sub, cls, msgtype, profile = subs[t]
                    offered = _adapted_qos(node, t, msgtype)
                    if (offered.reliability, offered.durability) != (profile.reliability, profile.durability):
                        node.destroy_subscription(sub)
                        subscribe(t, cls, msgtype)
            if len(subs) + len(skipped) < len(topics) and time.monotonic() - t_graph > 0.5:
                subscribe_new()
                t_graph = time.monotonic()
        for _ in range(20):   # drain what already arrived
            rclpy.spin_once(node, timeout_sec=0.0)
        path = bag.close()
        log(f"record: wrote {sum(counts.values())} messages to {path} "
            f"({', '.join(f'{t}: {n}' for t, n in counts.items())})")
        return {"messages": counts, "path": str(path)}
    except BaseException:
        bag.abort()
        raise
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("topics", nargs="+", help="topics to record")
    p.add_argument("--out", "-o", required=True, help="output rosbag2 folder (created when closed)")
    p.add_argument("--duration", type=float, default=0.0, metavar="S", help="stop after S seconds (default: on Ctrl-C)")
    p.add_argument("--max-messages", type=int, default=0, help="stop after this many messages in all")
    p.add_argument("--overwrite", action="store_true", help="replace an existing bag")
    return p


def main(argv: list[str], prog: str = "gabl record") -> int:
    a = parser(prog).parse_args(argv)
    record(a.out, a.topics, duration_s=a.duration, max_messages=a.max_messages, overwrite=a.overwrite)
    return 0


def ros_main() -> int:
    from gabl_ros.entry import ros_entry
    return ros_entry(main, "record")


if __name__ == "__main__":
    sys.exit(ros_main())
