"""The shipped Ray cluster, KubeRay and storage manifests parse, and their commands are real."""

import shlex
from pathlib import Path

import pytest

from trainer.config import load_config
from trainer.main import build_parser

ROOT = Path(__file__).resolve().parents[1]
yaml = pytest.importorskip("yaml")  # PyYAML comes with ray


def _train_args(command: str):
    words = shlex.split(command)
    assert words[:3] == ["python", "-m", "trainer.main"], command
    return build_parser().parse_args(words[3:])


def test_ray_cluster_launcher_config():
    cfg = yaml.safe_load((ROOT / "deploy/cluster/ray-cluster-aws.yaml").read_text())
    assert cfg["head_node_type"] in cfg["available_node_types"]
    assert cfg["available_node_types"]["head"]["resources"] == {"CPU": 0}
    assert any("ray start --head" in c for c in cfg["head_start_ray_commands"])
    assert any("$RAY_HEAD_IP:6379" in c for c in cfg["worker_start_ray_commands"])


def test_kuberay_rayjob_entrypoint_is_a_valid_training_command():
    job = yaml.safe_load((ROOT / "deploy/k8s/rayjob-train.yaml").read_text())
    assert (job["apiVersion"], job["kind"]) == ("ray.io/v1", "RayJob")
    args = _train_args(job["spec"]["entrypoint"])
    cfg = load_config(ROOT / args.config, args.set)
    assert cfg.scaling.use_gpu and cfg.runtime.bf16 and args.workers == 8
    assert args.store.startswith("s3://") and args.run_dir.startswith("s3://")
    spec = job["spec"]["rayClusterSpec"]
    gpus = sum(
        g["replicas"]
        * int(g["template"]["spec"]["containers"][0]["resources"]["limits"]["nvidia.com/gpu"])
        for g in spec["workerGroupSpecs"]
    )
    assert gpus == args.workers  # one GPU per Ray Train worker


def test_kuberay_raycluster_and_storage():
    rc = yaml.safe_load((ROOT / "deploy/k8s/raycluster.yaml").read_text())
    assert (rc["apiVersion"], rc["kind"]) == ("ray.io/v1", "RayCluster")
    assert rc["spec"]["headGroupSpec"]["rayStartParams"]["num-cpus"] == "0"
    claims = {
        v["persistentVolumeClaim"]["claimName"]
        for v in rc["spec"]["headGroupSpec"]["template"]["spec"]["volumes"]
        if "persistentVolumeClaim" in v
    }
    pvc = yaml.safe_load((ROOT / "deploy/k8s/storage.yaml").read_text())
    assert pvc["metadata"]["name"] in claims and pvc["spec"]["accessModes"] == ["ReadWriteMany"]
