"""`vlmpose bench --executor ray` on a two-node cluster whose head learns late that a node is lost.

Ray marks a node dead once its health checks have failed (15 s by default), while the driver learns
within about a second that the node's workers died. This cluster's head waits 300 s, longer than the
run, so the killed node's episode is always retried while Ray still lists its node as alive: the race
``tests/test_bench_ray_cluster.py`` meets only now and then (its head marks a lost node dead in ~1 s).
Both nodes run this checkout's Python (the wheel-installed node is ``test_bench_ray_cluster.py``'s).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from loopback_ray import LoopbackCluster
from test_bench_ray_cluster import (
    assert_every_row_ran_on_the_head_but_one,
    assert_losing_the_head_ends_the_run_in_one_line,
    bench_killing_the_second_node,
)

LATE_DEATH = {"RAY_health_check_period_ms": "1000", "RAY_health_check_failure_threshold": "300"}
"""A lost node is marked dead 300 s after it stops answering."""


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    made = None
    try:
        made = LoopbackCluster(tmp_path_factory.mktemp("late"), Path(sys.executable), env=LATE_DEATH)
        yield made
    finally:
        if made is not None:
            made.stop()


def test_a_killed_node_still_listed_alive_gets_no_retry_and_its_episode_reruns_on_the_other(cluster, tmp_path):
    """The second node is killed at its worker's first model call; Ray lists it as alive all through the
    run. Its episode runs again on the head and every task gets its row, none an error. (Before, the dead
    worker got a replacement Ray placed on that node, and the episode's one retry was sent to it: it
    waited there for ever, or died with it and was recorded as an error.)"""
    out = tmp_path / "run"
    proc = bench_killing_the_second_node(cluster, out, timeout=240, head_busy_s=8)  # a hang guard, below 300 s
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert_every_row_ran_on_the_head_but_one(cluster, out)


def test_a_killed_node_whose_raylet_still_takes_connections_gets_no_retry(cluster, tmp_path):
    """The second node's workers are killed and its raylet stopped: it still accepts connections, as a dying
    raylet does until its process is gone, but answers none. The node counts as lost: its episode runs again
    on the head and every task gets its row. (Before, a connection accepted was taken for a raylet alive, the
    retry went to a new worker Ray placed on that node, and it was recorded as an error: "died twice".)"""
    if cluster.worker.proc.poll() is not None:
        cluster.worker = cluster.add_worker()
    out = tmp_path / "run"
    proc = bench_killing_the_second_node(cluster, out, timeout=240, head_busy_s=8, raylet_frozen=True)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert_every_row_ran_on_the_head_but_one(cluster, out)


def test_a_head_that_hangs_mid_run_ends_the_command_in_one_line(cluster, tmp_path):
    """Every process of the head node is stopped once two rows are written (a machine that hangs: its ports
    still take connections, nothing answers): the command ends within a bound with one line, the finished
    rows on disk, exit status non-zero, as when the head is killed."""
    if cluster.worker.proc.poll() is not None or cluster.worker.frozen:
        cluster.worker = cluster.add_worker()
    assert_losing_the_head_ends_the_run_in_one_line(cluster, tmp_path / "run", cluster.head.freeze)
