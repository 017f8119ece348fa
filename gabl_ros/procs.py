"""Child processes for the demo and the ROS benchmark: started with the isolated ROS environment,
their output collected on a thread, stopped with SIGINT (as Ctrl-C does) and killed only if stuck."""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from gabl_core.errors import GablError

REPO = Path(__file__).resolve().parents[1]


def isolated_ros_env(domain: int | None = None) -> dict[str, str]:
    """os.environ with discovery on localhost and (unless ROS_DOMAIN_ID is set) a random domain,
    so that a demo or a benchmark does not talk to other ROS graphs on the network."""
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain is not None:
        env["ROS_DOMAIN_ID"] = str(domain)
    elif "ROS_DOMAIN_ID" not in env:
        env["ROS_DOMAIN_ID"] = str(random.SystemRandom().randint(20, 200))
    env["PYTHONUNBUFFERED"] = "1"
    return env


class Child:
    """`executable args...` (default: this Python) in the repository root, stdout+stderr collected."""

    def __init__(self, name: str, args: list[str], env: dict[str, str], echo: bool = False,
                 executable: str | None = None):
        self.name = name
        self.proc = subprocess.Popen([executable or sys.executable, *args], cwd=REPO, env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self.echo = echo
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line)
            if self.echo:
                print(f"[{self.name}] {line}", end="", flush=True)

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def wait_for(self, text: str, timeout: float) -> None:
        """Wait until `text` appears in the output; GablError with the output if it exits or times out."""
        t_end = time.monotonic() + timeout
        while text not in self.output:
            if self.proc.poll() is not None or time.monotonic() > t_end:
                time.sleep(0.2)
                why = f"exited with {self.proc.returncode}" if self.proc.poll() is not None else f"did not start in {timeout:.0f} s"
                tail = "\n".join(self.output.strip().splitlines()[-8:])
                raise GablError(f"{self.name} {why}:\n{tail}")
            time.sleep(0.05)

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT, as Ctrl-C does (SIGKILL after `timeout` s) -> exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._t.join(2.0)
        return self.proc.returncode
