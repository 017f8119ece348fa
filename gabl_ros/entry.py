"""What every executable of the package shares: ROS argument stripping, one-line errors, a stop
flag set by SIGINT/SIGTERM (so bags are closed and nodes destroyed in `finally`), and a node spun
on a background thread."""
from __future__ import annotations

import signal
import sys
import threading
from typing import Callable

from gabl_core.errors import GablError


def ros_entry(main: Callable[[list[str], str], int | None], prog: str) -> int:
    """Run `main(argv_without_ros_args, prog)` for a console script; GablError -> one line, exit 2."""
    # Our own options end where ROS's begin (rclpy's remove_ros_args would also eat `--remap a:=b`).
    argv = sys.argv[1:]
    if "--ros-args" in argv:
        argv = argv[:argv.index("--ros-args")]
    try:
        return int(main(argv, prog) or 0)
    except GablError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


class StopFlag:
    """SIGINT / SIGTERM set an Event instead of raising inside rclpy or a bag write."""

    def __init__(self):
        self.event = threading.Event()
        self.signal: int | None = None
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame) -> None:
        self.signal = signum
        self.event.set()

    def __bool__(self) -> bool:
        return self.event.is_set()

    def wait(self, seconds: float) -> bool:
        return self.event.wait(seconds)

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}


def init_rclpy(args: list[str] | None = None):
    """rclpy.init without rclpy's own signal handlers (StopFlag handles them) -> context."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    return rclpy


class SpinThread:
    """`node` spun by its own executor on a daemon thread, for a process whose main thread does other
    work (the demo's monitor, the tests' client).

    close() stops the executor and joins the thread before it destroys the node, so that no entity
    is freed under a wait that the spinning thread still holds."""

    def __init__(self, node: "rclpy.node.Node"):
        from rclpy.executors import SingleThreadedExecutor
        self.node = node
        self.executor = SingleThreadedExecutor(context=node.context)
        self.executor.add_node(node)
        self.thread = threading.Thread(target=self.executor.spin, name=f"spin {node.get_name()}", daemon=True)
        self.thread.start()

    def close(self, timeout: float = 5.0) -> bool:
        """-> whether the thread ended within `timeout` s. Only then is the node destroyed; a stuck
        thread keeps it, and process exit frees both."""
        self.executor.shutdown(timeout_sec=timeout)
        self.thread.join(timeout)
        if self.thread.is_alive():
            return False
        self.node.destroy_node()
        return True
