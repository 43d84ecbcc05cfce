"""``ray start --head`` + ``ray job submit -- python -m trainer.main``, end to end; then the
test stops the node it started (and no other Ray on the machine).

In its own module so that no other Ray instance of the test session is alive meanwhile."""

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from factories import make_store
from ray_nodes import cluster_env, free_port, node_ports, start_node, stop_nodes
from trainer_setup import tiny_config

from trainer import checkpoint as ckpt
from trainer.config import save_config

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def test_ray_job_submit_against_a_started_cluster(tmp_path):
    ray_bin = Path(sys.executable).with_name("ray")
    if not ray_bin.exists():
        pytest.skip(f"{ray_bin} missing: the ray CLI is not installed beside this Python")
    # validation sequence v long enough for the KITTI metric's 100 m segments, so the eval
    # service's line carries t_rel / r_rel (as in test_each_epoch_is_scored_during_training)
    store = make_store(tmp_path / "store", {"a": 40, "b": 40, "v": 130}, width=72, height=72)
    cfg_path = tmp_path / "job.toml"
    db = tmp_path / "eval.sqlite"  # the eval service on: its per-epoch line is in the log
    save_config(
        tiny_config(store, tmp_path / "run", "scaling.num_workers=2", f'eval.db="{db}"'), cfg_path
    )
    temp = Path(f"/tmp/rj{os.getpid()}")  # short: it holds Unix sockets
    env = cluster_env()  # the cluster and its clients hold one token of their own
    dash = free_port()
    # Every port Ray would take by default is chosen free, so a stray Ray elsewhere on the
    # machine cannot make the job agent fail to bind.
    gcs = free_port()
    start = [str(ray_bin), "start", "--head", f"--port={gcs}", "--num-cpus=2",
             f"--dashboard-port={dash}", f"--temp-dir={temp}", "--disable-usage-stats",
             *node_ports()]  # fmt: skip
    try:
        start_node(start, env, temp, gcs_port=gcs)
        deadline = time.monotonic() + 90
        while True:  # the job agent comes up a little after `ray start` returns
            job = subprocess.run(
                [str(ray_bin), "job", "submit", f"--address=http://127.0.0.1:{dash}",
                 "--working-dir", str(ROOT), "--", sys.executable, "-m", "trainer.main",
                 "--config", str(cfg_path), "-q"],
                env=env, capture_output=True, text=True, timeout=400,
            )  # fmt: skip
            if "No available agent" not in job.stderr + job.stdout or time.monotonic() > deadline:
                break
            time.sleep(2)
        assert job.returncode == 0, job.stdout[-3000:] + job.stderr[-3000:]
        assert "trainer: done" in job.stdout
        assert ckpt.read_meta(tmp_path / "run" / "epoch_0001")["epoch"] == 1
        # The quiet log at `ray job submit`: each epoch's line and the eval service's validation
        # t_rel / r_rel for it; none of Ray Train's controller lines (only with -v).
        log = job.stdout + job.stderr
        for epoch in (0, 1):
            assert re.search(rf"epoch +{epoch} +train loss [0-9.]+ +val loss", log), log[-3000:]
            assert re.search(rf"epoch +{epoch} +val t_rel [0-9.]+ % +r_rel [0-9.]+", log), log[
                -3000:
            ]
        for chatter in ("Running validations", "Staged validations", "Requesting resources",
                        "Attempting to start training worker group", "Launched async validation"):  # fmt: skip
            assert chatter not in log, chatter
    finally:
        stop_nodes([temp], gcs)
