"""A Ray cluster of several nodes on this machine, every server on 127.0.0.1, for tests and benchmarks.

Each node is its own ``ray start --block`` process (GCS and raylet on the head, a raylet on the others),
started by :data:`NODE_LAUNCHER` with the Python given (a node's workers run that Python), and stopped
by process id: never ``ray stop``, which stops every Ray of the machine.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ports import free_port
from proc_tree import cmdline, descendants

NODE_LAUNCHER = """
import sys
from ray._private import ray_constants, services
from ray.scripts.scripts import main
ray_constants.ENABLE_RAY_CLUSTER = True  # the environment's "0" (loopback addresses) would refuse a second node
services.resolve_ip_for_localhost = lambda host: host  # keep --node-ip-address 127.0.0.1 (Ray turns it into the LAN address)
sys.argv[0] = "ray"
sys.exit(main())
"""
"""``ray start`` with every server of the node on 127.0.0.1: Ray's own loopback mode
(``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, which its processes read) refuses a second node, and
outside it Ray replaces a loopback ``--node-ip-address`` by the machine's network address."""
NODE_ENV = {
    "RAY_USAGE_STATS_ENABLED": "0",
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",  # every Ray process of the node: its own address is 127.0.0.1
    # a dead node is known to the cluster in ~1 s rather than ~15 s (the default: every 3 s, 5 misses)
    "RAY_health_check_initial_delay_ms": "0",
    "RAY_health_check_period_ms": "500",
    "RAY_health_check_timeout_ms": "500",
    "RAY_health_check_failure_threshold": "2",
    # the workers at the priority of the test (Ray's default, 15, starves them behind any other work)
    "RAY_worker_niceness": "0",
}

DRIVER_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
"""Environment of a driver (``vlmpose bench --ray-address``) joining the cluster: its node address is 127.0.0.1 too,
so it finds the raylets there."""


class Node:
    """One ``ray start --block`` process and everything it started."""

    def __init__(
        self,
        python: Path,
        args: list[str],
        log: Path,
        cwd: Path,
        hide: Path | None = None,
        env: dict[str, str] | None = None,
    ) -> None:
        """hide : a folder this node sees empty (its own mount namespace, a tmpfs over it): a machine
        that does not share it.
        env : settings of the node's Ray over :data:`NODE_ENV`'s."""
        env = {"PATH": "/usr/bin:/bin", "HOME": os.environ.get("HOME", "/root"), **NODE_ENV, **(env or {})}
        self.log = log
        wrap = (
            []
            if hide is None
            else [
                "unshare",
                "--mount",
                "--propagation",
                "private",
                "sh",
                "-c",
                'mount -t tmpfs tmpfs "$0" && exec "$@"',
                str(hide),
            ]
        )
        self.proc = subprocess.Popen(
            [*wrap, str(python), "-c", NODE_LAUNCHER, "start", "--block", *args],
            stdout=log.open("w"),
            stderr=subprocess.STDOUT,
            cwd=cwd,
            env=env,
            start_new_session=True,  # its own process group, which its Ray processes share: killed at once
        )
        self.frozen: set[int] = set()  # its raylet, when stopped by kill(raylet_frozen=True)

    def wait_started(self, timeout: float = 90) -> None:
        deadline = time.monotonic() + timeout
        while "Ray runtime started" not in self.log.read_text():
            assert self.proc.poll() is None and time.monotonic() < deadline, self.log.read_text()[-3000:]
            time.sleep(0.2)

    def pids(self) -> set[int]:
        return {self.proc.pid} | descendants(self.proc.pid)

    def node_id(self) -> str:
        for pid in self.pids():
            for arg in cmdline(pid).split():
                if arg.startswith("--node_id="):
                    return arg.split("=", 1)[1]
        raise AssertionError("no raylet in " + self.log.read_text()[-2000:])

    def raylet(self) -> int:
        """The process id of the node's raylet."""
        for pid in self.pids():
            if "/raylet/raylet" in cmdline(pid).split(" ", 1)[0]:
                return pid
        raise AssertionError("no raylet in " + self.log.read_text()[-2000:])

    def freeze(self) -> None:
        """SIGSTOP to the node's every process (a machine that hangs: its kernel still completes connections
        to the node's ports, nothing answers). A later kill ends them."""
        self.frozen = self.pids()
        for pid in self.frozen:
            os.kill(pid, signal.SIGSTOP)

    def kill(self, *, raylet_frozen: bool = False) -> None:
        """SIGKILL to the node's every process at once (what a machine losing power looks like): to its process
        group in one call, so no process of it outlives another; then to any that left the group.

        raylet_frozen : the raylet is stopped (SIGSTOP) instead, and ``ray start`` with it (its death would end the
            raylet), the others killed: the raylet still accepts connections (the kernel completes them into its
            listening socket's queue) but answers none, as a raylet does in the moments its own death takes when
            its workers died first. A later kill ends them."""
        pids = self.pids()
        if raylet_frozen:
            self.frozen = {self.proc.pid, self.raylet()}
            for pid in self.frozen:
                os.kill(pid, signal.SIGSTOP)
        else:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except OSError:
                pass
            self.frozen = set()
        for pid in pids - self.frozen:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        if not self.frozen:
            self.proc.wait(timeout=30)


class LoopbackCluster:
    """A head node (this Python) and a second node (``worker_python``), one CPU each; :meth:`stop` ends both.

    env : settings of every node's Ray over :data:`NODE_ENV`'s (e.g. its health checks: how soon the head
        marks a lost node dead)."""

    def __init__(self, tmp: Path, worker_python: Path, env: dict[str, str] | None = None) -> None:
        self.tmp, self.worker_python, self.env = tmp, worker_python, env
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        # Ray's files in a folder of this cluster (short: its unix sockets' paths are limited to 107 bytes)
        self.temp_dir = Path(tempfile.mkdtemp(prefix="vr", dir="/tmp"))
        self.nodes: list[Node] = []
        try:
            self.head = self._add(
                Path(sys.executable), ["--head", "--port", str(self.port), "--include-dashboard", "false"]
            )
            self.worker = self.add_worker()
        except BaseException:
            self.stop()
            raise

    def _add(self, python: Path, args: list[str], hide: Path | None = None) -> Node:
        node = Node(
            python,
            [
                *args,
                "--node-ip-address",
                "127.0.0.1",
                "--num-cpus",
                "1",
                "--disable-usage-stats",
                "--temp-dir",
                str(self.temp_dir),
            ],
            self.tmp / f"node{len(self.nodes)}.log",
            self.tmp,
            hide,
            self.env,
        )
        self.nodes.append(node)
        node.wait_started()
        return node

    def add_worker(self, hide: Path | None = None) -> Node:
        return self._add(self.worker_python, ["--address", self.address], hide)

    def stop(self) -> None:
        for node in self.nodes:
            if node.proc.poll() is None:
                node.kill()
        # what a node left running on its own (none expected): found by this cluster's own temp folder
        for name in os.listdir("/proc"):
            if name.isdigit() and str(self.temp_dir) in cmdline(int(name)):
                try:
                    os.kill(int(name), signal.SIGKILL)
                except OSError:
                    pass
        shutil.rmtree(self.temp_dir, ignore_errors=True)
