"""The driver side: a Ray Train ``TorchTrainer`` running :func:`trainer.loop.run` on N workers.

Locally, ``ray.init()`` starts a private Ray instance; under ``ray job submit`` (``RAY_ADDRESS``
set) it joins the cluster. ``ScalingConfig`` comes from the config's ``[scaling]`` table (gloo
on CPU workers, NCCL with ``use_gpu``), ``FailureConfig(max_failures)`` and
``CheckpointConfig(num_to_keep)`` from ``[checkpoint]``. Ray persists each epoch's checkpoint at
``RUN_DIR/epoch_NNNN`` (``RunConfig(storage_path=RUN_DIR's parent, name=RUN_DIR's name)``);
RUN_DIR may be a ``pyarrow.fs`` URI (``s3://bucket/runs/gru``): Ray's storage gets our retrying
filesystem for it (``_storage``).
While ``fit()`` runs, a thread follows RUN_DIR/metrics.jsonl for the progress bar (rank 0
uploads it after every epoch where RUN_DIR is a URI, so the bar moves per epoch there).

The console: rank 0's lines (one per epoch: train and validation loss, pairs/s, data wait)
and, with ``eval.db``, one per checkpoint the eval service scored (validation t_rel, r_rel),
printed by the validation task as the score arrives. Ray's own INFO lines (the driver's
"Started a local Ray instance", the TrainController's resource requests, worker group and
validation bookkeeping, the workers' per-report lines) are held back to warnings and errors
unless ``verbose`` (``python -m trainer.main -v``): ``ray.init(logging_level=...)`` for the
driver, ``RunConfig(logging_config=LoggingConfig(log_level=...))`` for Ray Train's
``ray.train.*`` loggers in the controller and the workers, and the workers' file-named
loggers by :func:`trainer.loop.train_loop_per_worker`.

Placement (``trainer.placement``): before ``fit()`` the workers' ask is checked against the
cluster (an ask its nodes cannot hold is said, and fails at once, in one line, where the cluster
cannot grow: a private instance); while ``fit()`` runs, a thread
follows the worker group's placement group, says what is asked and what the cluster has once a
minute while it waits, and after ``scaling.placement_timeout_s`` stops the run with
:class:`trainer.placement.PlacementError`. Ray Train's own start timeout
(``RAY_TRAIN_WORKER_GROUP_START_TIMEOUT_S``, 60 s, then a traceback and a retry for ever) is
set above ours.
"""

from __future__ import annotations

import functools
import json
import os
import threading
from pathlib import Path

import tomli_w
from tqdm import tqdm

from trainer.config import ConfigError, TrainConfig, config_to_dict, save_config

# Passed on to every Ray worker: how to reach object storage (AWS_ENDPOINT_URL, credentials,
# region; pyarrow reads them on each node). Not the shard cache's folder: that is each node's
# own (POSECONVGRU_CACHE in the environment `ray start` ran in, or the default).
# POSECONVGRU_STORAGE_*: the storage settings of the project's own (POSECONVGRU_STORAGE_RETRY_S,
# how long a transient object-storage error is retried), which every worker's reads and writes
# must honour as the driver's do.
STORAGE_ENV = ("AWS_", "POSECONVGRU_STORAGE_")

# Measured on Ray 2.61 (FIELD-NOTES): worker prints once, no preemption watcher, a faster
# health check, no usage stats; several seconds less per fit().
RAY_ENV = {
    "RAY_TRAIN_ENABLE_PRINT_PATCH": "0",
    "RAY_TRAIN_ENABLE_PREEMPTION_WATCHER": "0",
    "RAY_TRAIN_HEALTH_CHECK_INTERVAL_S": "0.2",
    "RAY_USAGE_STATS_ENABLED": "0",
}


def _job_env_vars() -> dict:
    """The env_vars of the Ray job this driver runs in (``ray job submit --runtime-env-json``),
    or {} outside a job."""
    raw = os.environ.get("RAY_JOB_CONFIG_JSON_ENV_VAR")
    if not raw:
        return {}
    try:
        return json.loads(raw).get("runtime_env", {}).get("env_vars", {}) or {}
    except (ValueError, AttributeError):
        return {}


def fit(cfg: TrainConfig, progress: bool = True, log=print, train_fn=None, verbose: bool = False):
    """Train with Ray Train; returns the ``ray.train.Result``. ``train_fn`` replaces the
    per-worker function (tests wrap :func:`trainer.loop.train_loop_per_worker` to look inside
    the ranks or install a step hook). ``verbose``: Ray's own INFO lines too (the controller's
    resource requests, worker group, validation tasks); else its warnings and errors only."""
    from trainer import placement

    for k, v in RAY_ENV.items():
        os.environ.setdefault(k, v)  # read when Ray is imported: before it
    # Ray Train's start timeout above ours (trainer.placement): the driver's value reaches the
    # controller (Ray Train passes this variable on from the driver's environment).
    os.environ[placement.RAY_START_TIMEOUT_ENV] = (
        f"{placement.ray_start_timeout_s(cfg.scaling.placement_timeout_s):g}"
    )
    from core.store import ClipStore
    from trainer.config import check_against_store
    from trainer.retention import apply_retention

    run_dir = _resolve_paths(cfg)
    check_against_store(cfg, ClipStore.open(cfg.data.store))  # before Ray: nothing to retry
    write_run_config(cfg)
    level = "INFO" if verbose else "WARNING"
    _start_ray(_worker_env(cfg), level)
    cluster = _check_placement(cfg, log)
    trainer = _trainer(cfg, run_dir, train_fn, _validation(cfg, run_dir), level)
    s = cfg.scaling
    ask = placement.ask_of(s)
    log(
        f"trainer: {s.num_workers} Ray Train worker(s) ({'GPU, nccl' if s.use_gpu else 'CPU, gloo'}): "
        f"{ask.describe()}, of the cluster's {cluster.describe(ask)}; run directory {run_dir}"
    )
    watch = placement.PlacementWatch(
        ask, s.placement_timeout_s, functools.partial(_stop, trainer), log
    )
    result = _fit_following(trainer, run_dir, progress, watch)
    # Every scoring task has finished now: epochs kept only while pending can go.
    apply_retention(cfg, log=log)
    return result


def _resolve_paths(cfg: TrainConfig):
    """Make the config's paths absolute (Ray's workers and ``ray job submit``'s unpacked copy
    run elsewhere); returns the run directory as a Path, or the URI as it is (Path() would
    fold its "//": pyarrow and Ray resolve it)."""
    from trainer import checkpoint as ckpt

    cfg.run_dir = _absolute(cfg.run_dir)
    cfg.data.store = _absolute(cfg.data.store)
    if cfg.init_from:
        cfg.init_from = _absolute(cfg.init_from)
    return cfg.run_dir if ckpt.is_uri(cfg.run_dir) else Path(cfg.run_dir)


def _worker_env(cfg: TrainConfig) -> dict:
    """The environment of every Ray process of the run (``runtime_env`` env_vars)."""
    env = dict(RAY_ENV)
    # Object storage as the driver reaches it (endpoint, credentials): the workers and the
    # eval task may run on nodes started without these variables. Not those the Ray job was
    # submitted with (ray job submit --runtime-env-json): its workers inherit them, and Ray
    # refuses to merge a variable given twice.
    given = _job_env_vars()
    env.update(
        {k: v for k, v in os.environ.items() if k.startswith(STORAGE_ENV) and k not in given}
    )
    if cfg.runtime.threads > cfg.scaling.cpus_per_worker:
        # More torch threads than CPUs per worker: OpenMP's default spin-wait makes the
        # oversubscribed threads burn each other's time (an epoch of the demo took > 5 min
        # instead of 60 s with 2 threads in each of 2 workers on 2 vCPUs); passive waiting
        # runs it at about the speed of one thread. Read at OpenMP start: set before workers.
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    return env


def _start_ray(env: dict, level: str) -> None:
    """``ray.init()``: a private instance, or the cluster of ``RAY_ADDRESS`` (``ray job
    submit``); the driver's "ray" logger at ``level`` ("Started a local Ray instance" is
    INFO)."""
    import logging

    import ray

    if not ray.is_initialized():
        ray.init(
            address=os.environ.get("RAY_ADDRESS"),
            log_to_driver=True,
            logging_level=getattr(logging, level),
            runtime_env={"env_vars": env},
        )


def _check_placement(cfg: TrainConfig, log):
    """Before ``fit()``: an ask the cluster's nodes cannot hold is said here, or fails in one
    line where the cluster cannot grow (``trainer.placement.check_fits``). A private instance
    cannot grow: too few CPUs is a config error naming the field to lower. Returns the cluster
    as it was (``trainer.placement.Cluster``)."""
    import ray

    from trainer import placement

    s = cfg.scaling
    private = not os.environ.get("RAY_ADDRESS")
    need = s.num_workers * s.cpus_per_worker
    have = ray.cluster_resources().get("CPU", 0.0)
    if private and need > have:
        raise ConfigError(
            f"{s.num_workers} worker(s) x scaling.cpus_per_worker = {s.cpus_per_worker} need "
            f"{need:g} CPUs; this machine's Ray instance has {have:g}: lower --workers or "
            f"set scaling.cpus_per_worker (e.g. --set scaling.cpus_per_worker={have / s.num_workers:g})"
        )
    ask, cluster = placement.ask_of(s), placement.cluster_now()
    said = placement.check_fits(ask, cluster, s.placement_timeout_s, private)
    if said:
        log(said)
    return cluster


def _stop(trainer, pg_ids: list[str]) -> bool:
    """The placement watch's ``stop_run``: kill the run's controller (it blocks in the
    placement group's wait, so nothing gentler reaches it); ``fit()`` then raises, and
    :func:`_fit_following` removes the waiting placement groups ``pg_ids`` and raises the
    watch's PlacementError. False where there is no handle to the controller (``fit()`` off
    the main thread)."""
    return trainer.kill_controller()


def _validation(cfg: TrainConfig, run_dir):
    """The eval service during training (with ``eval.db``; else None): Ray Train runs the
    validator on every reported checkpoint, asynchronously, and merges its metrics (val_t_rel,
    val_r_rel) into the record; :func:`scored_and_said` prints them as they arrive."""
    if not cfg.eval.db:
        return None
    from ray.train import ValidationConfig, ValidationTaskConfig

    cfg.eval.db = _absolute(cfg.eval.db)
    return ValidationConfig(
        fn=functools.partial(scored_and_said, validator()),
        task_config=ValidationTaskConfig(
            fn_kwargs={
                "run_dir": str(run_dir),
                "db": cfg.eval.db,
                "store": cfg.data.store,
                "sequences": cfg.eval.sequences
                or cfg.data.val_sequences + cfg.data.generalisation_sequences,
            }
        ),
        ray_remote_kwargs={"num_cpus": cfg.eval.cpus},
    )


def _storage(run_dir) -> dict:
    """Where Ray persists the checkpoints: RUN_DIR's parent; a URI on our own filesystem, so
    that Ray's uploads and downloads ride out an outage as every other read and write does
    (``core.store.retry``), not Ray's own client, which gives up at the first refused
    connection."""
    from trainer import checkpoint as ckpt

    parent = ckpt.parent(run_dir)
    if not ckpt.is_uri(parent) or str(parent).startswith("file://"):
        return {"storage_path": str(parent)}
    fs, path = ckpt.resolve(parent)
    return {"storage_path": path, "storage_filesystem": fs}


def _trainer(cfg: TrainConfig, run_dir, train_fn, validation, level: str):
    """The ``TorchTrainer`` of the run: ``[scaling]``, ``[checkpoint]``, Ray's log level."""
    from ray.train import CheckpointConfig, FailureConfig, LoggingConfig, RunConfig, ScalingConfig

    from trainer import checkpoint as ckpt
    from trainer import placement
    from trainer.loop import train_loop_per_worker

    s = cfg.scaling
    # A TorchTrainer that keeps its controller's handle: the placement watch stops it.
    return placement.watched_trainer_class()(
        train_fn or train_loop_per_worker,
        train_loop_config={
            "config": config_to_dict(cfg),
            "ray_log_level": level,
        },
        scaling_config=ScalingConfig(
            num_workers=s.num_workers,
            use_gpu=s.use_gpu,
            # The one definition of the ask: the placement check and watch say this one.
            resources_per_worker=placement.resources_per_worker(s),
        ),
        run_config=RunConfig(
            name=ckpt.name(run_dir),
            **_storage(run_dir),
            failure_config=FailureConfig(max_failures=cfg.checkpoint.max_failures),
            # Retention is ours (trainer.retention.apply_retention): newest N *and* the best.
            checkpoint_config=CheckpointConfig(num_to_keep=None),
            # Ray Train's own ray.train.* lines, in the controller and the workers.
            logging_config=LoggingConfig(log_level=level),
        ),
        validation_config=validation,
    )


def _fit_following(trainer, run_dir, progress: bool, watch):
    """``trainer.fit()`` while a thread follows metrics.jsonl for the progress bar and
    ``watch`` (a ``trainer.placement.PlacementWatch``) the worker group's placement; a run the
    watch stopped raises its PlacementError (one line: Ray's ActorDiedError of the killed
    controller says nothing the user can act on)."""
    from trainer.placement import PlacementError

    stop = threading.Event()
    bar = threading.Thread(target=_follow, args=(run_dir, stop, progress), daemon=True)
    bar.start()
    try:
        with watch:
            result = trainer.fit()
    except Exception:
        if watch.gave_up:
            # The controller is dead now: its waiting placement group can go (left, Ray would
            # grant it later and hold its CPUs until the instance ends).
            trainer.remove_waiting(watch.waiting)
            raise PlacementError(watch.gave_up) from None
        raise
    finally:
        stop.set()
        bar.join(timeout=2)
    if watch.gave_up:
        raise PlacementError(watch.gave_up)
    return result


def write_run_config(cfg: TrainConfig) -> None:
    """``RUN_DIR/config.toml``, the resolved config (uploaded where RUN_DIR is a URI)."""
    from trainer import checkpoint as ckpt

    if ckpt.is_uri(cfg.run_dir):
        ckpt.write_text(ckpt.join(cfg.run_dir, "config.toml"), tomli_w.dumps(config_to_dict(cfg)))
        return
    Path(cfg.run_dir).mkdir(parents=True, exist_ok=True)
    save_config(cfg, Path(cfg.run_dir) / "config.toml")


def _absolute(path: str) -> str:
    if "://" in path or not path:
        return path
    return str(Path(path).resolve())


def _follow(run_dir, stop: threading.Event, enabled: bool) -> None:
    """Progress bar of training steps from the records rank 0 appends to metrics.jsonl
    (``run_dir``: a path or URI; object storage is polled every 5 s, not every 0.5 s)."""
    import pyarrow.fs as pafs

    from trainer import checkpoint as ckpt

    fs, root = ckpt.resolve(run_dir)
    path = f"{root}/metrics.jsonl"
    every = 0.5 if isinstance(fs, pafs.LocalFileSystem) else 5.0

    def size() -> int | None:
        try:
            info = fs.get_file_info(path)
        except OSError:  # a transient storage error: try again next time
            return None
        return info.size if info.type == pafs.FileType.File else None

    offset = size() or 0
    bar = None
    while not stop.wait(every):
        n = size()
        if n is None or n <= offset:
            continue
        try:
            with fs.open_input_file(path) as f:
                f.seek(offset)
                chunk = f.read()
        except OSError:
            continue
        complete = chunk[: chunk.rfind(b"\n") + 1]
        offset += len(complete)
        for line in complete.decode("utf-8").splitlines():
            try:  # a line a killed rank 0 cut short is blanked on resume (trainer/runlog.py)
                rec = json.loads(line)
            except ValueError:
                continue
            if not isinstance(rec, dict) or "kind" not in rec:
                continue
            if rec["kind"] == "start":
                total = rec["epochs"] * rec["steps_per_epoch"]
                done = rec["start_epoch"] * rec["steps_per_epoch"]
                if bar is not None:
                    bar.close()  # a restarted worker group starts over from its checkpoint
                bar = tqdm(
                    total=total,
                    initial=done,
                    unit="step",
                    desc="train",
                    disable=not enabled or None,
                )
            elif bar is not None and rec["kind"] in ("step", "epoch"):
                bar.n = rec["step"]
                post = {"loss": f"{rec.get('loss', rec.get('train_loss', 0)):.4f}"}
                if "val_loss" in rec:
                    post["val"] = f"{rec['val_loss']:.4f}"
                bar.set_postfix(post, refresh=True)
    if bar is not None:
        bar.close()


VALIDATORS = "poseconvgru.validators"  # the entry-point group of checkpoint validators


def validator(name: str = "kitti"):
    """The function that scores each reported checkpoint while training runs: Ray Train's
    ``ValidationConfig`` fn, ``fn(checkpoint, run_dir, db, store, sequences) -> dict``.

    Looked up by entry point (pyproject.toml: ``kitti`` is the eval service's
    ``deploy.evaluate.service:validate_checkpoint``), so the trainer depends on the call, not
    on the package above it that implements it (the layering: trainer imports nothing from
    deploy)."""
    from importlib.metadata import entry_points

    found = [ep for ep in entry_points(group=VALIDATORS) if ep.name == name]
    if not found:
        raise ConfigError(
            f"no checkpoint validator {name!r} in the entry points of {VALIDATORS!r}: the "
            "project is not installed (pip install -e . from the repository root), or "
            "installed from an older checkout; eval.db needs it"
        )
    return found[0].load()


def scored_and_said(score, checkpoint, **kwargs) -> dict:
    """The validation task's function: ``score(checkpoint, **kwargs)`` (the validator), then
    its line printed (``trainer.runlog.scored_line``: the epoch's validation t_rel and r_rel),
    which Ray forwards to the driver's console as the score arrives."""
    from trainer import checkpoint as ckpt
    from trainer.runlog import scored_line

    metrics = score(checkpoint, **kwargs)
    name = ckpt.name(checkpoint.path)
    m = ckpt.NAME.match(name)
    print(scored_line(int(m.group(1)) if m else name, metrics), flush=True)
    return metrics
