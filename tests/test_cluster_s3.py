"""A two-node Ray cluster on one machine and a real S3 server (moto's) on 127.0.0.1, end to end:

    ingest kitti --ray -> s3://          (chunks as Ray tasks on both nodes, each uploading)
    ray job submit -- python -m trainer.main --workers 2   (one rank on each node, DDP)
    evaluate serve s3://.../run --once   (the eval service)
    evaluate nightly (runs, stores and the night's output on s3://)
    deploy export -> s3://, deploy infer s3:// model on an s3:// store -> s3://

Each node is its own ``ray start`` with its own temp dir and a custom resource (``slot_a``,
``slot_b``) so work can be pinned; the nodes are started *without* the S3 endpoint and
credentials, which reach the tasks and workers only as users pass them (the driver's
environment, ``ray job submit --runtime-env-json``). Nothing the two nodes run shares a local
path: the store, the run directory, the night and the model all live in the bucket, and each
node runs in a mount namespace of its own where the other's folders are empty (the second node
cannot see the ingest source, which only the head's driver reads).

In its own module so that no other Ray instance of the test session is alive meanwhile."""

import json
import os
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
from factories import make_kitti
from ray_nodes import cluster_env, free_port, node_ports, start_node, stop_nodes

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
RAY = Path(sys.executable).with_name("ray")


def _run(cmd, env, timeout=300, check=True):
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    if check:
        assert done.returncode == 0, f"{cmd[:4]}...\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Head (slot_a) and a second node (slot_b), 1 CPU and one ``trainer_slot`` each, their
    own temp dirs, and no AWS_* variables."""
    if not RAY.exists():
        pytest.skip(f"{RAY} missing: the ray CLI is not installed beside this Python")
    # Each node and each client holds the cluster's token (ray_nodes.cluster_env).
    base = cluster_env({k: v for k, v in os.environ.items() if not k.startswith("AWS_")})
    tag = f"{os.getpid() % 100000}"
    temps = [Path(f"/tmp/rh{tag}"), Path(f"/tmp/rw{tag}")]  # short: they hold Unix sockets
    gcs, dash = free_port(), free_port()
    head = [str(RAY), "start", "--head", f"--port={gcs}", "--num-cpus=1",
            '--resources={"slot_a": 1, "trainer_slot": 1}', f"--dashboard-port={dash}", f"--temp-dir={temps[0]}",
            "--disable-usage-stats", *node_ports()]  # fmt: skip
    worker = [str(RAY), "start", f"--address=127.0.0.1:{gcs}", "--num-cpus=1",
              '--resources={"slot_b": 1, "trainer_slot": 1}', f"--temp-dir={temps[1]}", *node_ports()]  # fmt: skip
    caches = [tmp_path_factory.mktemp("cache-a"), tmp_path_factory.mktemp("cache-b")]
    head_only = tmp_path_factory.mktemp("head-only")  # the ingest source: the head's disk only
    hides = _can_hide()
    if not hides:
        warnings.warn(
            "unshare --mount is not permitted here: the nodes see each other's files", stacklevel=1
        )
    env = {**base, "RAY_ADDRESS": f"127.0.0.1:{gcs}"}
    try:
        # each node's processes get its own shard cache (POSECONVGRU_CACHE of `ray start`) and
        # see an empty folder where the other's files are; `ray start` returns once its raylet
        # has registered, so the head is up before the second node starts
        nodes = ((head, caches[0], temps[0], [caches[1]], gcs),
                 (worker, caches[1], temps[1], [caches[0], head_only], None))  # fmt: skip
        for cmd, cache, temp, hide, own_gcs in nodes:
            node_env = {**base, "POSECONVGRU_CACHE": str(cache)}
            try:
                start_node(_hiding(hide, cmd) if hides else cmd, node_env, temp,
                           2 if hides else 3, gcs_port=own_gcs)  # fmt: skip
            except AssertionError as e:
                if not hides:
                    raise
                # a node that comes up only where it sees it all: the rest still runs on two
                warnings.warn(f"a node did not start in a mount namespace of its own, so the "
                              f"nodes see each other's files:\n{e}", stacklevel=1)  # fmt: skip
                hides = False
                start_node(cmd, node_env, temp, gcs_port=own_gcs)
        _wait_for_nodes(env, 2)
        yield {"gcs": f"127.0.0.1:{gcs}", "dashboard": f"http://127.0.0.1:{dash}", "env": base,
               "caches": caches, "head_only": head_only, "hides": hides}  # fmt: skip
    finally:
        stop_nodes(temps, gcs)


def _wait_for_nodes(env: dict[str, str], count: int, within_s: float = 60) -> None:
    """Wait until the cluster at ``env``'s RAY_ADDRESS has ``count`` nodes alive."""
    deadline = time.monotonic() + within_s
    while True:
        probe = _run([sys.executable, "-c", "import ray; ray.init(); "
                      "print(sum(n['Alive'] for n in ray.nodes()))"], env, check=False)  # fmt: skip
        if probe.stdout.strip().endswith(str(count)) or time.monotonic() > deadline:
            break
        time.sleep(1)
    assert probe.stdout.strip().endswith(str(count)), probe.stdout + probe.stderr


def _can_hide() -> bool:
    """Whether this machine lets a process start in a mount namespace of its own (root, or
    unprivileged user namespaces)."""
    probe = [shutil.which("unshare") or "unshare", "--mount", "--propagation", "private", "true"]
    try:
        return subprocess.run(probe, capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _hiding(folders: list[Path], cmd: list[str]) -> list[str]:
    """``cmd`` in a mount namespace of its own where each of ``folders`` is an empty tmpfs: a
    node's processes (``ray start`` daemonises them, and they stay in the namespace) cannot see
    what is on the other node's disk, as on two machines."""
    mounts = " && ".join(f'mount -t tmpfs -o size=1m none "{f}"' for f in folders)
    return ["unshare", "--mount", "--propagation", "private", "sh", "-c",
            f'{mounts} && exec "$@"', "sh", *cmd]  # fmt: skip


def _visible_on(cluster: dict, resource: str, path: Path) -> bool:
    """Whether a task on the node holding ``resource`` sees ``path``."""
    code = (
        "import os, ray; ray.init(log_to_driver=False)\n"
        f"f = ray.remote(num_cpus=0, resources={{{resource!r}: 0.01}})(os.path.exists)\n"
        f"print('visible', ray.get(f.remote({str(path)!r})))"
    )
    done = _run([sys.executable, "-c", code], {**cluster["env"], "RAY_ADDRESS": cluster["gcs"]})
    return "visible True" in done.stdout


def _nodes_of(cluster: dict, kind: str, name: str) -> set[str]:
    """Node ids of the ``kind`` ("tasks" or "actors") called ``name``, from `ray list` (Ray's
    state API), run with the cluster's token (this test process may hold another one, from a
    local ray.init() of an earlier test)."""
    key = "name" if kind == "tasks" else "class_name"
    done = _run([str(RAY), "list", kind, f"--filter={key}={name}", "--limit=10000",
                 "--format=json", f"--address={cluster['gcs']}"], cluster["env"])  # fmt: skip
    return {r["node_id"] for r in json.loads(done.stdout) if r.get("node_id")}


def test_ingest_train_evaluate_export_infer_on_two_nodes_and_s3(cluster, s3, tmp_path):
    env = {**cluster["env"], **s3.env}  # the user's shell: it has the endpoint and the keys
    src = make_kitti(cluster["head_only"] / "kitti", {"00": 40, "01": 40, "02": 24}, width=72,
                     height=72)  # fmt: skip
    store, run = s3.uri("stores/kitti"), s3.uri("runs/gru")
    if cluster["hides"]:  # the second node cannot see the source folder (nor the head's cache)
        assert _visible_on(cluster, "slot_a", src) and not _visible_on(cluster, "slot_b", src)

    # 1. ingest --ray: chunks as tasks on both nodes, each uploading its own shards, the tasks
    # on the second node from the source bytes the driver sent with them
    _run([sys.executable, "-m", "ingest.cli", "kitti", str(src), "--out", store,
          "--frames-per-shard", "4", "--ray", cluster["gcs"], "-q"], env)  # fmt: skip
    assert len(_nodes_of(cluster, "tasks", "_run_chunk")) == 2
    _run([sys.executable, "-m", "ingest.cli", "verify", store], env)
    # a plain local --out on a two-node cluster: refused before anything is written (each
    # task would write onto its own node's disk)
    local = _run([sys.executable, "-m", "ingest.cli", "kitti", str(src), "--out",
                  str(tmp_path / "local"), "--ray", cluster["gcs"], "-q"], env, check=False)  # fmt: skip
    assert local.returncode == 1 and "the Ray cluster has 2 nodes" in local.stderr
    assert not (tmp_path / "local" / "manifest.json").exists()

    # 2. ray job submit: 2 DDP workers pinned one per node (slot_a / slot_b)
    config = tmp_path / "job.toml"
    config.write_text(
        f'epochs = 2\nrun_dir = "{run}"\n'
        f'[data]\nstore = "{store}"\ntrain_sequences = ["00", "01"]\nval_sequences = ["02"]\n'
        "clip_length = 3\nclip_stride = 2\nmax_skip = 1\nhflip_prob = 0.0\nnum_workers = 0\n"
        "[model]\nwidth = 0.0625\nimage_width = 72\nimage_height = 72\ndropout = 0.0\n"
        "[optim]\nbatch_size = 4\n"
        # one trainer_slot a worker, and each node has one: a rank on each node
        "[scaling]\nnum_workers = 2\ncpus_per_worker = 0.5\n"
        "[scaling.resources_per_worker]\ntrainer_slot = 1\n"
    )
    aws_keys = {k: v for k, v in env.items() if k.startswith("AWS_")}
    job = [str(RAY), "job", "submit", f"--address={cluster['dashboard']}", "--working-dir",
           str(ROOT), "--runtime-env-json", json.dumps({"env_vars": aws_keys}), "--",
           sys.executable, "-m", "trainer.main", "--config", str(config), "-q"]  # fmt: skip
    done = _run(job, {k: v for k, v in env.items() if not k.startswith("AWS_")}, timeout=600)
    assert "trainer: done" in done.stdout
    assert len(_nodes_of(cluster, "actors", "RayTrainWorker")) == 2
    # each rank read its frames through its own node's cache
    assert all(any(c.rglob("*-*")) for c in cluster["caches"])

    from trainer import checkpoint as ckpt

    for k, v in s3.env.items():
        os.environ.setdefault(k, v)  # this process reads the bucket too (s3 fixture's env)
    assert [ckpt.name(d) for d in ckpt.listed(run)][:1] == ["epoch_0001"]

    # 3. the eval service, once over the run on S3
    db = tmp_path / "eval.sqlite"
    _run([sys.executable, "-m", "deploy.evaluate.cli", "serve", run, "--db", str(db),
          "--store", store, "--sequences", "02", "--once"], env)  # fmt: skip

    # 4. the nightly: runs, stores and the night on S3
    nightly = tmp_path / "nightly.toml"
    nightly.write_text(
        f'db = "{db}"\nout = "{s3.uri("nightly")}"\n'
        f'[[runs]]\nname = "gru"\nrun_dir = "{run}"\n'
        f'[[stores]]\nname = "kitti"\nstore = "{store}"\nsequences = ["02"]\n'
    )
    _run([sys.executable, "-m", "deploy.evaluate.cli", "nightly", "--config", str(nightly)], env)
    keys = [o["Key"] for o in s3.client.list_objects_v2(Bucket=s3.bucket, Prefix="nightly/")
            .get("Contents", [])]  # fmt: skip
    assert any(k.endswith("/summary.json") for k in keys)
    assert any(k.endswith("report/report.html") for k in keys)

    # 5. export to S3, infer from S3 on the S3 store to S3
    model = s3.uri("models/gru")
    _run([sys.executable, "-m", "deploy.cli", "export", f"{run}/epoch_0001", "--format", "onnx",
          "--out", model], env)  # fmt: skip
    out = _run([sys.executable, "-m", "deploy.cli", "infer", model, store, "--sequence", "02",
                "--out", s3.uri("vo"), "-q"], env)  # fmt: skip
    assert f"{s3.uri('vo')}/02.txt" in out.stdout
    poses = s3.client.get_object(Bucket=s3.bucket, Key="vo/02.txt")["Body"].read().decode()
    assert len(poses.splitlines()) == 24
