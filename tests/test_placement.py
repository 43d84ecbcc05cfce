"""A run the cluster cannot place fails in one line (trainer/placement.py).

The unit tests check the ask, the checks before ``fit()`` and the watch's timing with a fake
clock. The cluster tests start ``ray start --head --num-cpus=2`` (its own temp dir and ports)
and ``ray job submit`` tiny runs it cannot place: one asking more CPUs than the cluster has
(said before ``fit()``), one asking what another job holds; both are given up after
``scaling.placement_timeout_s``, in one line. Before trainer/placement.py both ran for ever (Ray
Train's WorkerGroupStartupTimeoutError every 60 s, then a retry): the submit's own timeout
fails them here instead of hanging."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from ray_nodes import cluster_env, free_port, node_ports, start_node, stop_nodes
from trainer_setup import tiny_config, tiny_store

from trainer import placement
from trainer.config import ConfigError, load_config, save_config
from trainer.placement import Ask, Cluster, PlacementError, PlacementWatch

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 20  # scaling.placement_timeout_s of the cluster tests
NOISE = ("Traceback", "WorkerGroupStartupTimeoutError")


# --- the ask, the cluster, the checks before fit() ---------------------------------------------


def _cluster(cpus: float, free: float, nodes: list[float] | None = None, **extra) -> Cluster:
    nodes = nodes if nodes is not None else [cpus]
    return Cluster(
        total={"CPU": cpus, "memory": 1e9},
        free={"CPU": free},
        nodes=[{"CPU": c} for c in nodes],
        **extra,
    )


def test_the_ask_is_what_the_trainer_is_given():
    cfg = load_config(None, ["scaling.num_workers=2", "scaling.cpus_per_worker=2"])
    ask = placement.ask_of(cfg.scaling)
    assert ask == Ask(2, {"CPU": 2.0})
    assert ask.describe() == "2 workers x 2 CPU = 4 CPU"
    cfg = load_config(
        None, ["scaling.use_gpu=true", "scaling.resources_per_worker={trainer_slot = 1}"]
    )
    assert placement.ask_of(cfg.scaling).describe() == (
        "1 worker x (1 CPU, 1 GPU, 1 trainer_slot) = 1 CPU, 1 GPU, 1 trainer_slot"
    )
    assert _cluster(2, 0).describe(Ask(1, {"CPU": 1.0, "GPU": 1.0})) == (
        "2 CPU (0 free), 0 GPU (0 free) on 1 node"
    )


def test_an_ask_larger_than_the_cluster_is_said_before_fit():
    ask = Ask(2, {"CPU": 2.0})
    # A cluster: nodes may join (an autoscaler that reports no limits, an operator), so it is
    # said before fit() and waited for.
    said = placement.check_fits(ask, _cluster(2, 2), timeout_s=20, private=False)
    assert said == (
        "trainer: the cluster as it is cannot place the run (more than it has in all): it asks "
        "2 workers x 2 CPU = 4 CPU; the cluster has 2 CPU (2 free) on 1 node; waiting up to "
        "20 s for nodes to join (scaling.placement_timeout_s)"
    )
    said = placement.check_fits(ask, _cluster(2, 2), timeout_s=0, private=False)
    assert said.endswith("waiting for nodes to join (scaling.placement_timeout_s = 0: for ever)")
    # A private instance never grows: refused at once, in one line, whatever the timeout.
    with pytest.raises(PlacementError) as err:
        placement.check_fits(ask, _cluster(2, 2), timeout_s=0, private=True)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("this machine's Ray instance cannot place the run")
    assert "asks 2 workers x 2 CPU = 4 CPU; the cluster has 2 CPU (2 free) on 1 node" in msg
    # An autoscaler that may add the CPUs: waited for ...
    assert placement.check_fits(ask, _cluster(2, 2, grows_to={"CPU": 8.0}), 600, private=False)
    # ... one whose limits cannot hold the ask: refused at once.
    with pytest.raises(PlacementError, match="autoscaler grows it to at most 3 CPU"):
        placement.check_fits(ask, _cluster(2, 2, grows_to={"CPU": 3.0}), 600, private=False)


def test_an_ask_the_cluster_holds_passes_even_when_busy():
    ask = Ask(2, {"CPU": 1.0})
    assert placement.check_fits(ask, _cluster(2, 0), timeout_s=600, private=False) is None
    assert placement.check_fits(Ask(3, {"CPU": 0.1}), _cluster(0.3, 0.3), 600, False) is None


def test_a_worker_bigger_than_every_node_cannot_be_placed_though_the_total_is_enough():
    # 3 CPUs in all, on three 1-CPU nodes: no node holds a 2-CPU worker.
    with pytest.raises(PlacementError, match=r"its nodes hold 0 of the 1 workers") as err:
        placement.check_fits(Ask(1, {"CPU": 2.0}), _cluster(3, 3, [1, 1, 1]), 600, True)
    assert "3 CPU (3 free) on 3 nodes" in str(err.value)
    assert placement.holds({"CPU": 4.0, "GPU": 1.0}, {"CPU": 1.0, "GPU": 1.0}) == 1
    assert placement.holds({"CPU": 4.0}, {"CPU": 1.0, "GPU": 1.0}) == 0


def test_the_timeout_is_a_config_field():
    assert load_config(None).scaling.placement_timeout_s == 600.0
    assert load_config(None, ["scaling.placement_timeout_s=0"]).scaling.placement_timeout_s == 0
    with pytest.raises(ConfigError, match=r"scaling.placement_timeout_s is -1.0; it must be >= 0"):
        load_config(None, ["scaling.placement_timeout_s=-1"])
    assert placement.ray_start_timeout_s(20) == 20 + placement.RAY_MARGIN_S
    assert placement.ray_start_timeout_s(0) == placement.FOREVER_S


def test_the_storage_retry_setting_reaches_the_ray_workers(monkeypatch):
    """(trainer.launch.STORAGE_ENV, beside the placement work in launch.py.) The project's
    storage settings go to every Ray worker as the endpoint and credentials do."""
    from trainer.launch import _worker_env

    monkeypatch.setenv("POSECONVGRU_STORAGE_RETRY_S", "90")
    monkeypatch.setenv("POSECONVGRU_CACHE", "node-cache")  # each node's own: not passed on
    env = _worker_env(load_config(None))
    assert env["POSECONVGRU_STORAGE_RETRY_S"] == "90" and "POSECONVGRU_CACHE" not in env


# --- the watch while fit() runs (a fake clock) -------------------------------------------------


class FakeClock:
    """Ten seconds pass at every look."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        self.now += 10.0
        return self.now


def _watch(timeout_s: float, pending, lines: list[str], looks: int = 10_000, for_s: float = 10):
    """Run a watch on a fake clock until it stops the run, says ``looks`` lines or ``for_s``
    seconds pass (hundreds of looks a second)."""
    stopped = threading.Event()

    def stop_run(ids):
        assert ids == ["pg"]  # the placement groups still waiting: removed after the kill
        stopped.set()

    watch = PlacementWatch(Ask(1, {"CPU": 2.0}), timeout_s, stop_run, lines.append,
                           pending=pending, snapshot=lambda: _cluster(2, 0), clock=FakeClock(),
                           poll_s=0.0005)  # fmt: skip
    with watch:
        deadline = time.monotonic() + for_s
        while not stopped.is_set() and time.monotonic() < deadline and len(lines) < looks:
            time.sleep(0.005)
    return watch, stopped


def test_the_watch_says_the_wait_once_a_minute_then_gives_up():
    lines: list[str] = []
    watch, stopped = _watch(300, lambda: ["pg"], lines)
    assert stopped.is_set()
    # Said at the start (after the first look), then every 60 s of the fake clock, never after
    # the give-up at 300 s: at 0, 60, 120, 180, 240.
    said_at = [int(re.search(r"\((\d+) s so far\)", s).group(1)) for s in lines]
    assert said_at == [0, 60, 120, 180, 240]
    assert all("place 1 worker x 2 CPU = 2 CPU (" in s for s in lines)
    assert all("s so far); it has 2 CPU (0 free) on 1 node" in s for s in lines)
    assert "giving up in 300 s (scaling.placement_timeout_s)" in lines[0]
    assert watch.gave_up.startswith("the cluster did not place the run's workers in 300 s")
    assert watch.waiting == ["pg"]
    assert "(0 free) on 1 node: wait for other jobs to free it, add nodes" in watch.gave_up
    assert "asks 1 worker x 2 CPU = 2 CPU; the cluster has 2 CPU (0 free)" in watch.gave_up
    # An ask the cluster can never hold: said so, and no waiting for other jobs advised.
    watch = PlacementWatch(Ask(2, {"CPU": 2.0}), 20, None, pending=lambda: [],
                           snapshot=lambda: _cluster(2, 2))  # fmt: skip
    assert watch.message(21).endswith(
        "the cluster has 2 CPU (2 free) on 1 node (more than it has in all): add nodes, lower "
        "--workers or the resources per worker, or set scaling.placement_timeout_s=0 to wait "
        "for ever"
    )


def test_the_watch_waits_for_ever_with_0_and_forgets_a_wait_that_ended():
    lines: list[str] = []
    watch, stopped = _watch(0, lambda: ["pg"], lines, looks=3)
    assert not stopped.is_set() and watch.gave_up is None
    assert "waiting for ever (scaling.placement_timeout_s = 0)" in lines[0]
    # Placed after 40 s, then waiting again: the second wait starts from 0 (and is said).
    looks = iter([["pg"]] * 5 + [[]] + [["pg"]] * 100_000)
    lines = []
    watch, stopped = _watch(100, lambda: next(looks), lines)
    assert stopped.is_set()
    assert [int(re.search(r"\((\d+) s so far\)", s).group(1)) for s in lines] == [0, 0, 60]


def test_a_watch_that_cannot_stop_the_run_only_warns():
    # fit() off the main thread: no handle to the controller, stop_run says False.
    lines: list[str] = []
    asked = threading.Event()

    def stop_run(ids):
        asked.set()
        return False

    watch = PlacementWatch(Ask(1, {"CPU": 2.0}), 30, stop_run, lines.append, pending=lambda: ["pg"],
                           snapshot=lambda: _cluster(2, 0), clock=FakeClock(), poll_s=0.0005)  # fmt: skip
    with watch:
        deadline = time.monotonic() + 10
        while not (asked.is_set() and len(lines) > 1) and time.monotonic() < deadline:
            time.sleep(0.005)
    assert asked.is_set() and watch.gave_up is None  # fit() is not turned into an error
    assert lines[-1].startswith("trainer: warning: the cluster did not place the run's workers")
    assert lines[-1].endswith("so the run cannot be stopped from here")


def test_nothing_is_said_while_nothing_waits():
    lines: list[str] = []
    watch, stopped = _watch(20, lambda: [], lines, looks=1, for_s=0.3)
    assert lines == [] and not stopped.is_set() and watch.gave_up is None


# --- fit() in this process: the watch stops the run and leaves nothing behind -------------------


@pytest.mark.slow
def test_fit_gives_up_and_leaves_no_placement_group_behind(tmp_path):
    """Before the cluster tests (their ``ray start`` cluster is not up yet): a private
    instance whose CPUs an actor holds. The killed controller's placement group is removed,
    so once the holder is gone its CPUs are free (left, Ray would grant the orphan them)."""
    import ray

    from trainer.launch import fit

    class Hold:  # defined here: Ray's workers cannot import this test module
        def ready(self) -> int:
            return 1

    store = tiny_store(tmp_path / "store")
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        hold = ray.remote(num_cpus=2)(Hold).remote()
        ray.get(hold.ready.remote())
        cfg = tiny_config(store, tmp_path / "run", "scaling.cpus_per_worker=2",
                          "scaling.placement_timeout_s=5")  # fmt: skip
        lines: list[str] = []
        with pytest.raises(
            PlacementError,
            match=r"did not place the run's workers in \d+ s \(scaling.placement_timeout_s = 5\)",
        ):
            fit(cfg, progress=False, log=lines.append)
        assert [s for s in lines if "trainer: waiting for the cluster" in s], lines
        states = [pg["state"] for pg in ray.util.placement_group_table().values()]
        assert states == ["REMOVED"], states  # the run's one, removed after the kill
        ray.kill(hold)
        deadline = time.monotonic() + 20
        while ray.available_resources().get("CPU", 0) < 2:
            assert time.monotonic() < deadline, f"CPUs still held: {ray.available_resources()}"
            time.sleep(0.5)
        time.sleep(3)  # an orphaned placement group would be granted the freed CPUs by now
        assert ray.available_resources().get("CPU", 0) == 2
    finally:
        ray.shutdown()


# --- a real cluster, ray job submit -------------------------------------------------------------


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A running 2-CPU cluster: (ray binary, dashboard address, env with its token, GCS address)."""
    ray_bin = Path(sys.executable).with_name("ray")
    if not ray_bin.exists():
        pytest.skip(f"{ray_bin} missing: the ray CLI is not installed beside this Python")
    temp = Path(f"/tmp/rp{os.getpid()}")  # short: it holds Unix sockets
    env, dash, gcs = cluster_env(), free_port(), free_port()
    start = [str(ray_bin), "start", "--head", f"--port={gcs}", "--num-cpus=2",
             f"--dashboard-port={dash}", f"--temp-dir={temp}", "--disable-usage-stats",
             *node_ports()]  # fmt: skip
    try:
        start_node(start, env, temp, gcs_port=gcs)
        yield ray_bin, f"http://127.0.0.1:{dash}", env, f"127.0.0.1:{gcs}"
    finally:
        stop_nodes([temp], gcs)


def _submit(cluster, cfg_path: Path, *args: str, limit_s: float):
    """``ray job submit`` of ``python -m trainer.main --config CFG ARGS``: (rc, output,
    seconds); fails the test if it has not ended after ``limit_s``."""
    ray_bin, address, env, _ = cluster
    cmd = [str(ray_bin), "job", "submit", f"--address={address}", "--working-dir", str(ROOT),
           "--", sys.executable, "-m", "trainer.main", "--config", str(cfg_path), "-q", *args]  # fmt: skip
    deadline = time.monotonic() + 90
    while True:  # the job agent comes up a little after `ray start` returns
        t0 = time.monotonic()
        try:
            job = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=limit_s)
        except subprocess.TimeoutExpired as exc:
            said = (exc.stdout or b"")[-3000:] + (exc.stderr or b"")[-3000:]
            pytest.fail(
                f"the job had not ended after {limit_s:.0f} s:\n{said.decode(errors='replace')}"
            )
        took = time.monotonic() - t0
        out = job.stdout + job.stderr
        if "No available agent" not in out or time.monotonic() > deadline:
            return job.returncode, out, took
        time.sleep(2)


def _error_lines(out: str) -> set[str]:
    # `ray job submit` repeats the job's last logs in its failure status: distinct lines.
    return {line.strip() for line in out.splitlines() if "trainer: error:" in line}


@pytest.mark.slow
def test_a_run_larger_than_the_cluster_fails_in_one_line(cluster, tmp_path):
    cfg_path = tmp_path / "job.toml"
    save_config(tiny_config(tiny_store(tmp_path / "store"), tmp_path / "run"), cfg_path)
    rc, out, took = _submit(cluster, cfg_path, "--workers", "2", "--set",
                            "scaling.cpus_per_worker=2", "--set",
                            f"scaling.placement_timeout_s={TIMEOUT_S}", limit_s=TIMEOUT_S + 60)  # fmt: skip
    assert rc != 0, out[-3000:]
    # Said before fit(): the cluster as it is cannot hold it.
    assert "trainer: the cluster as it is cannot place the run (more than it has in all)" in out
    errors = _error_lines(out)
    assert len(errors) == 1, out[-3000:]
    (line,) = errors
    assert f"s (scaling.placement_timeout_s = {TIMEOUT_S}): it asks" in line, line
    assert "asks 2 workers x 2 CPU = 4 CPU; the cluster has 2 CPU (2 free)" in line, line
    assert not [n for n in NOISE if n in out], out[-3000:]


@pytest.mark.slow
def test_a_run_waiting_for_cpus_another_job_holds_gives_up_in_one_line(cluster, tmp_path):
    _, _, env, gcs = cluster
    # Another driver holds both CPUs (an actor of 2) until the test ends.
    hold = (
        "import ray, time\n"
        f"ray.init(address={gcs!r}, log_to_driver=False)\n"
        "@ray.remote(num_cpus=2)\n"
        "class Hold:\n"
        "    def ready(self):\n"
        "        return 1\n"
        "h = Hold.remote()\n"
        "ray.get(h.ready.remote())\n"
        "print('held', flush=True)\n"
        "time.sleep(600)\n"
    )
    said = tmp_path / "holder.log"
    with said.open("w") as log:
        holder = subprocess.Popen([sys.executable, "-c", hold], env=env, stdout=log,
                                  stderr=subprocess.STDOUT)  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while "held" not in said.read_text().split():
            assert holder.poll() is None and time.monotonic() < deadline, said.read_text()
            time.sleep(0.5)
        cfg_path = tmp_path / "job.toml"
        save_config(tiny_config(tiny_store(tmp_path / "store"), tmp_path / "run"), cfg_path)
        rc, out, took = _submit(cluster, cfg_path, "--set", "scaling.cpus_per_worker=2", "--set",
                                f"scaling.placement_timeout_s={TIMEOUT_S}", limit_s=TIMEOUT_S + 60)  # fmt: skip
    finally:
        holder.kill()
        holder.wait()
    assert rc != 0, out[-3000:]
    assert took >= TIMEOUT_S, f"gave up after {took:.1f} s, before the timeout"
    waiting = {s.strip() for s in out.splitlines() if "trainer: waiting" in s}
    assert len(waiting) == 1, out[-3000:]  # said at the start; a minute never passes here
    assert "place 1 worker x 2 CPU = 2 CPU (0 s so far); it has 2 CPU (0 free)" in waiting.pop()
    errors = _error_lines(out)
    assert len(errors) == 1, out[-3000:]
    (line,) = errors
    assert f"s (scaling.placement_timeout_s = {TIMEOUT_S}): it asks" in line, line
    assert "asks 1 worker x 2 CPU = 2 CPU; the cluster has 2 CPU (0 free)" in line, line
    assert not [n for n in NOISE if n in out], out[-3000:]
