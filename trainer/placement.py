"""Can the cluster place the run's Ray Train workers, and saying so while it cannot.

Ray Train 2.61 asks for the worker group as one placement group (a bundle of
``resources_per_worker`` per worker) and, if the cluster does not grant it within
``RAY_TRAIN_WORKER_GROUP_START_TIMEOUT_S`` (60 s), logs a ``WorkerGroupStartupTimeoutError``
traceback and asks again, for ever: a job the cluster cannot place never ends. Here instead:

* before ``fit()`` (:func:`check_fits`): an ask the nodes could not hold even idle (more than
  they have in all, or a worker bigger than every node) is refused at once where the cluster
  cannot grow (a private instance; past its autoscaler's reported limits), and said where it
  may (nodes may join: the watch below waits for them);
* while ``fit()`` runs (:class:`PlacementWatch`, a driver thread): the run's pending placement
  group is followed in the GCS's table; while the scheduler finds no resources for it, one line
  says what the run asks and what the cluster has (in all and free), at the start of the wait
  and once a minute, and after ``scaling.placement_timeout_s`` the controller is stopped and
  ``fit()`` ends in :class:`PlacementError` (one line, exit 1). Ray's own start timeout is put
  above ours (:func:`ray_start_timeout_s`), so its retries and tracebacks do not happen.

Resources are Ray's names and units: ``CPU``, ``GPU`` (counts), custom ones as given.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass

from core.errors import PoseConvGRUError

RAY_START_TIMEOUT_ENV = "RAY_TRAIN_WORKER_GROUP_START_TIMEOUT_S"
"""Ray Train's placement wait before its own WorkerGroupStartupTimeoutError and retry."""
WAIT_SAY_EVERY_S = 60.0
"""The waiting line is repeated this often (and said once when the wait starts)."""
POLL_S = 2.0
"""How often the watch reads the placement group table (one GCS call)."""
RAY_MARGIN_S = 120.0
"""Ray Train's own start timeout is ours plus this: ours decides; Ray's only fires (with its
traceback and a retry) should the watch not see the placement group."""
FOREVER_S = 365 * 24 * 3600.0
"""Ray's start timeout when ours is 0 (wait for ever): a year."""
NO_ROOM = ("NO_RESOURCES", "INFEASIBLE")
"""Scheduling states of a pending placement group the scheduler found no room for."""


class PlacementError(PoseConvGRUError):
    """The cluster cannot place the run's workers (now or within the placement timeout)."""


@dataclass(frozen=True)
class Ask:
    """What the run asks of the cluster: ``workers`` bundles of ``per_worker`` each."""

    workers: int
    per_worker: dict[str, float]

    def total(self) -> dict[str, float]:
        return {k: self.workers * v for k, v in self.per_worker.items()}

    def describe(self) -> str:
        """``2 workers x 2 CPU = 4 CPU``; ``2 workers x (2 CPU, 1 GPU) = 4 CPU, 2 GPU``."""
        each = amounts(self.per_worker)
        if len(self.per_worker) > 1:
            each = f"({each})"
        plural = "s" if self.workers != 1 else ""
        return f"{self.workers} worker{plural} x {each} = {amounts(self.total())}"


def ask_of(scaling) -> Ask:
    """The ask of a ``trainer.config.ScalingConfig``: the same resources per worker the
    ``TorchTrainer`` is given (``trainer.launch._trainer``)."""
    return Ask(scaling.num_workers, resources_per_worker(scaling))


def resources_per_worker(scaling) -> dict[str, float]:
    """``ray.train.ScalingConfig(resources_per_worker=...)`` of the config's ``[scaling]``."""
    return {
        "CPU": float(scaling.cpus_per_worker),
        **({"GPU": 1.0} if scaling.use_gpu else {}),
        **{k: float(v) for k, v in scaling.resources_per_worker.items()},
    }


def _order(name: str) -> tuple:
    return ({"CPU": 0, "GPU": 1}.get(name, 2), name)


def amounts(resources: dict[str, float]) -> str:
    """``4 CPU, 2 GPU, 2 trainer_slot``: CPU, GPU, then custom resources by name."""
    return ", ".join(f"{resources[k]:g} {k}" for k in sorted(resources, key=_order))


@dataclass(frozen=True)
class Cluster:
    """What the cluster has, for the resources of an ask."""

    total: dict[str, float]
    """Every alive node's resources, summed (``ray.cluster_resources()``)."""
    free: dict[str, float]
    """Not held by anything now (``ray.available_resources()``)."""
    nodes: list[dict[str, float]]
    """Each alive node's resources (``ray.nodes()``)."""
    grows_to: dict[str, float] | None = None
    """The most the autoscaler may grow the cluster to (its cluster config), or None: no
    autoscaler (or none that reports one)."""

    def describe(self, ask: Ask) -> str:
        """``2 CPU (0 free) on 1 node``, over the ask's resources."""
        have = ", ".join(
            f"{self.total.get(k, 0.0):g} {k} ({self.free.get(k, 0.0):g} free)"
            for k in sorted(ask.per_worker, key=_order)
        )
        n = len(self.nodes)
        return f"{have} on {n} node{'s' if n != 1 else ''}"


def cluster_now() -> Cluster:
    """The cluster this process's ``ray.init()`` joined, as it is now."""
    import ray

    try:
        from ray._private.state import state  # the autoscaler's limits: Ray Train reads them too

        grows_to = state.get_max_resources_from_cluster_config()
    except Exception:  # not in this Ray: treated as no autoscaler
        grows_to = None
    return Cluster(
        total=dict(ray.cluster_resources()),
        free=dict(ray.available_resources()),
        nodes=[dict(n["Resources"]) for n in ray.nodes() if n.get("Alive")],
        grows_to=grows_to,
    )


def holds(node: dict[str, float], per_worker: dict[str, float]) -> int:
    """How many workers' bundles fit on an empty ``node`` (a bundle is never split)."""
    # + 1e-9: 0.3 / 0.1 is 2.999... in floats; a node of 0.3 CPU holds three 0.1-CPU bundles
    fits = [math.floor(node.get(k, 0.0) / v + 1e-9) for k, v in per_worker.items() if v > 0]
    return min(fits, default=1 << 30)


def never_fits(ask: Ask, cluster: Cluster) -> str | None:
    """Why the cluster's nodes, even all idle, cannot hold the ask (a phrase), or None."""
    total = ask.total()
    short = [k for k in total if cluster.total.get(k, 0.0) + 1e-9 < total[k]]
    if short:
        return "more than it has in all"
    room = sum(holds(node, ask.per_worker) for node in cluster.nodes)
    if room < ask.workers:
        biggest = max((holds(n, ask.per_worker) for n in cluster.nodes), default=0)
        return (
            f"its nodes hold {room} of the {ask.workers} workers (a worker's "
            f"{amounts(ask.per_worker)} must be on one node; the fullest node holds {biggest})"
        )
    return None


def exceeds_autoscaler(ask: Ask, cluster: Cluster) -> bool:
    if cluster.grows_to is None:
        return False
    return any(cluster.grows_to.get(k, 0.0) + 1e-9 < v for k, v in ask.total().items())


def check_fits(ask: Ask, cluster: Cluster, timeout_s: float, private: bool) -> str | None:
    """Before ``fit()``: for an ask the cluster's nodes cannot hold even idle, raise
    :class:`PlacementError` where the cluster cannot grow past it, else return the line to say
    (nodes may join: the placement watch waits ``timeout_s`` for them); None when it fits.

    ``private``: this process's own Ray instance (``ray.init()`` without an address), which
    never grows. A cluster grows as far as its autoscaler's limits where Ray reports them (as
    Ray Train's own check reads them); where it reports none it may still grow (an autoscaler
    that reports no limits, as a ``ray up`` cluster's may not; an operator adding nodes), so it
    is waited for."""
    reason = never_fits(ask, cluster)
    if reason is None:
        return None
    what = f"it asks {ask.describe()}; the cluster has {cluster.describe(ask)}"
    fix = (
        "lower --workers or the resources per worker (scaling.cpus_per_worker, scaling.use_gpu, "
        "scaling.resources_per_worker)"
    )
    if private:
        raise PlacementError(
            f"this machine's Ray instance cannot place the run ({reason}): {what}: {fix}"
        )
    if exceeds_autoscaler(ask, cluster):
        raise PlacementError(
            f"the cluster cannot place the run: {what}, and its autoscaler grows it to at "
            f"most {amounts({k: cluster.grows_to.get(k, 0.0) for k in ask.per_worker})}: {fix}"
        )
    wait = (
        f"waiting up to {timeout_s:g} s for nodes to join (scaling.placement_timeout_s)"
        if timeout_s > 0
        else "waiting for nodes to join (scaling.placement_timeout_s = 0: for ever)"
    )
    return f"trainer: the cluster as it is cannot place the run ({reason}): {what}; {wait}"


def ray_start_timeout_s(timeout_s: float) -> float:
    """``RAY_TRAIN_WORKER_GROUP_START_TIMEOUT_S`` for a placement timeout of ``timeout_s``."""
    return FOREVER_S if timeout_s <= 0 else timeout_s + RAY_MARGIN_S


class PlacementWatch:
    """A driver thread that follows this job's worker-group placement while ``fit()`` runs.

    ``stop_run(pg_ids)`` is called (from this thread) once a placement has waited
    ``timeout_s`` (0: never), with the ids of the placement groups still waiting (kept in
    :attr:`waiting`: remove them once the run's controller is dead, not before: its wait would
    log a traceback); :attr:`gave_up` then holds the one-line message. A ``stop_run`` that
    returns False could not stop the run: the message is logged as a warning instead and
    ``gave_up`` stays None. ``log`` gets the waiting lines.
    ``snapshot`` (tests): returns a :class:`Cluster`; ``pending`` (tests): returns the ids of
    this job's placement groups that wait for resources (empty: none waits)."""

    def __init__(self, ask: Ask, timeout_s: float, stop_run, log=print, pending=None,
                 snapshot=cluster_now, clock=time.monotonic, poll_s: float = POLL_S):  # fmt: skip
        self.ask, self.timeout_s, self.stop_run, self.log = ask, timeout_s, stop_run, log
        self.pending = pending or _job_placement_waiting()
        self.snapshot, self.clock, self.poll_s = snapshot, clock, poll_s
        self.gave_up: str | None = None
        self.waiting: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="placement-watch", daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        since = said = None
        while not self._stop.wait(self.poll_s):
            try:
                waiting = self.pending()
            except Exception:  # a GCS hiccup: look again next time
                continue
            now = self.clock()
            if not waiting:
                since = said = None  # placed (or not asked yet): a later wait starts over
                continue
            if since is None:
                since = now
            waited = now - since
            if self.timeout_s > 0 and waited >= self.timeout_s:
                # Set before the kill: fit() raises as soon as the controller is dead.
                self.gave_up, self.waiting = self.message(waited), list(waiting)
                if self.stop_run(self.waiting) is False:  # could not stop it: only say so
                    self.gave_up = None
                    self.log(f"trainer: warning: {self.message(waited)}; fit() runs off the "
                             "main thread, so the run cannot be stopped from here")  # fmt: skip
                return
            if said is None or now - said >= WAIT_SAY_EVERY_S:
                said = now
                self._say(waited)

    def _say(self, waited: float) -> None:
        try:
            have = self.snapshot().describe(self.ask)
        except Exception:
            return
        left = (
            f"giving up in {self.timeout_s - waited:.0f} s (scaling.placement_timeout_s)"
            if self.timeout_s > 0
            else "waiting for ever (scaling.placement_timeout_s = 0)"
        )
        self.log(
            f"trainer: waiting for the cluster to place {self.ask.describe()} ({waited:.0f} s "
            f"so far); it has {have}; {left}"
        )
        sys.stdout.flush()  # a job's driver log is a file: block-buffered

    def message(self, waited: float) -> str:
        try:
            cluster = self.snapshot()
        except Exception:
            have, reason = "(could not be read)", None
        else:
            have, reason = cluster.describe(self.ask), never_fits(self.ask, cluster)
        fix = (
            f" ({reason}): add nodes, lower --workers or the resources per worker"
            if reason
            else ": wait for other jobs to free it, add nodes, lower --workers or the "
            "resources per worker"
        )
        return (
            f"the cluster did not place the run's workers in {waited:.0f} s "
            f"(scaling.placement_timeout_s = {self.timeout_s:g}): it asks {self.ask.describe()}; "
            f"the cluster has {have}{fix}, or set scaling.placement_timeout_s=0 to wait for ever"
        )


def _job_placement_waiting():
    """``pending()`` for this process's Ray job: the ids (hex) of its placement groups (Ray
    Train's worker group is one) that are pending with no room found by the scheduler. A
    placement group's id ends with its job's id (Ray's PlacementGroupID layout); the table is
    the GCS's own (``ray.util.placement_group_table``)."""
    import ray
    from ray.util import placement_group_table

    job = ray.get_runtime_context().get_job_id()

    def pending() -> list[str]:
        return [
            pg_id
            for pg_id, pg in placement_group_table().items()
            if pg_id.endswith(job)
            and pg["state"] == "PENDING"
            and pg["stats"]["scheduling_state"] in NO_ROOM
        ]

    return pending


def remove_placement_groups(pg_ids: list[str]) -> None:
    """Remove placement groups by id (hex): a waiting one left behind by a killed controller
    would otherwise be granted later and hold the resources until the Ray instance ends (seen:
    the next ``fit()`` in the same process then waited for its own predecessor's). Ray Train's
    PlacementGroupCleaner only removes a worker group's group once it was placed."""
    import ray
    from ray.util.placement_group import PlacementGroup, remove_placement_group

    for pg_id in pg_ids:
        try:
            remove_placement_group(PlacementGroup(ray.PlacementGroupID(bytes.fromhex(pg_id))))
        except Exception:  # removed meanwhile (the job ended): nothing left to do
            pass


def _actor_pid(actor) -> int | None:
    """The process id of ``actor`` (the GCS's actor table), or None where it cannot be read."""
    try:
        from ray._private.state import actors

        return actors(actor_id=actor._actor_id.hex()).get("Pid") or None
    except Exception:
        return None


def _wait_gone(pid: int | None, wait_s: float) -> None:
    """Until process ``pid`` (on this node) has exited, at most ``wait_s``."""
    import os

    deadline = time.monotonic() + wait_s
    while pid and time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        except OSError:  # not ours to signal: it exists
            pass
        time.sleep(0.1)


def watched_trainer_class():
    """``TorchTrainer`` that keeps the handle of the controller actor it starts, so a
    placement watch can stop it (:meth:`kill_controller`): the controller blocks in the
    placement group's wait, so only ``ray.kill`` reaches it. Ray 2.61 hands the handle to
    ``_register_sigint_handler`` (on the main thread only; elsewhere it stays None: the watch
    then only warns, and Ray's own start timeout, ours + RAY_MARGIN_S, brings back its
    traceback and retry)."""
    from ray.train.torch import TorchTrainer

    class WatchedTorchTrainer(TorchTrainer):
        controller = None
        controller_pid = None

        def _register_sigint_handler(self, controller):
            self.controller = controller
            super()._register_sigint_handler(controller)

        def kill_controller(self) -> bool:
            """Kill the controller (False: no handle to it)."""
            import ray

            if self.controller is None:
                return False
            self.controller_pid = _actor_pid(self.controller)
            ray.kill(self.controller, no_restart=True)
            return True

        def remove_waiting(self, pg_ids: list[str], wait_s: float = 10.0) -> None:
            """Once the killed controller's process has exited (it is on the driver's node:
            Ray Train puts it there), remove its waiting placement groups: removed while it
            still waits on one, it logs a traceback ("Placement group ... does not exist")."""
            _wait_gone(self.controller_pid, wait_s)
            remove_placement_groups(pg_ids)

    return WatchedTorchTrainer
