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
    # Ray's own schema: the file is one `ray up` accepts (a misspelt key or mode fails here).
    from ray.autoscaler._private.util import prepare_config, validate_config

    validate_config(prepare_config(cfg))
    assert cfg["auth_mode"] == "token"  # `ray up` ships the token to every node


def _ray_cluster_specs(nightly: bool = True):
    """(file, RayClusterSpec) of every Ray cluster the KubeRay manifests start: the training
    RayCluster and RayJob, and with ``nightly`` the nightly's RayJob (a string inside its
    ConfigMap; a small CPU cluster of its own, without the S3 Secret or a pinned rayVersion)."""
    for name in ("deploy/k8s/raycluster.yaml", "deploy/k8s/rayjob-train.yaml"):
        doc = yaml.safe_load((ROOT / name).read_text())
        yield name, doc["spec"].get("rayClusterSpec", doc["spec"])
    if not nightly:
        return
    name = "deploy/nightly/k8s-cronjob.yaml"
    docs = list(yaml.safe_load_all((ROOT / name).read_text()))
    maps = [d for d in docs if d["kind"] == "ConfigMap" and "rayjob.yaml" in d.get("data", {})]
    yield name, yaml.safe_load(maps[0]["data"]["rayjob.yaml"])["spec"]["rayClusterSpec"]


def test_every_ray_cluster_runs_with_the_token_the_docs_tell_users_to_make():
    """Ray 2.61 runs every cluster with token authentication (a `ray start --head` without a
    token refuses to start: tests/test_cluster_s3.py gives each node and client the token):
    every KubeRay cluster takes its token from the one Secret that storage.yaml and
    docs/deploy.md tell a user to create, so a client can hold it too."""
    specs = list(_ray_cluster_specs())
    assert len(specs) == 3
    for name, spec in specs:
        assert spec["authOptions"] == {"mode": "token", "secretName": "poseconvgru-ray-token"}, name
    create = "kubectl create secret generic poseconvgru-ray-token --from-literal=auth_token="
    assert create in (ROOT / "deploy/k8s/storage.yaml").read_text()
    assert create in (ROOT / "docs/deploy.md").read_text()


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


def test_every_ray_pod_gets_the_s3_variables_as_the_two_node_test_needs_them():
    """tests/test_cluster_s3.py proves the nodes need nothing but the AWS_* variables (and the
    store and run on s3://): every head and worker container of the KubeRay manifests gets them
    from the poseconvgru-s3 Secret."""
    for name, spec in _ray_cluster_specs(nightly=False):
        groups = [spec["headGroupSpec"], *spec["workerGroupSpecs"]]
        for g in groups:
            for c in g["template"]["spec"]["containers"]:
                refs = [e["secretRef"]["name"] for e in c.get("envFrom", []) if "secretRef" in e]
                assert refs == ["poseconvgru-s3"], (name, c["name"])


def _dockerfile():
    parse = pytest.importorskip("dockerfile_parse", reason="dockerfile-parse is a dev dependency")
    df = parse.DockerfileParser(path=str(ROOT / "Dockerfile"))
    return df, df.structure


def test_the_dockerfile_builds_the_image_the_manifests_name_with_the_pinned_versions():
    """No container runtime can pull rayproject/ray here: what can be checked without one is."""
    import re
    import tomllib

    import ray

    df, steps = _dockerfile()
    args = {}
    for s in steps:
        if s["instruction"] == "ARG":
            k, _, v = s["value"].partition("=")
            args[k] = v
    froms = [s["value"] for s in steps if s["instruction"] == "FROM"]
    assert froms == ["rayproject/ray:${RAY_VERSION}-py311-gpu"]  # the official image, CUDA
    ray_version = args["RAY_VERSION"]
    # The Ray the tests run is the Ray of the image, of every manifest, and of pyproject's pin.
    assert ray.__version__ == ray_version
    for name, spec in _ray_cluster_specs(nightly=False):
        assert spec["rayVersion"] == ray_version, name
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert f"ray[default,train]>={ray_version.rsplit('.', 1)[0]}" in project["dependencies"]
    assert project["requires-python"] == ">=3.11"  # py311 in the tag satisfies it
    # torch: the same pin as scripts/bootstrap.sh, installed before the project, as there.
    boot = (ROOT / "scripts/bootstrap.sh").read_text()
    assert f"TORCH_SPEC=${{TORCH_SPEC:-{args['TORCH_SPEC']}}}" in boot
    runs = [s["value"] for s in steps if s["instruction"] == "RUN"]
    torch_at = next(i for i, r in enumerate(runs) if '"${TORCH_SPEC}"' in r)
    project_at = next(
        i for i, r in enumerate(runs) if re.search(r"pip install [^\n]*\s\.(\s|$)", r)
    )
    assert torch_at < project_at
    check = re.search(r"-c '(import core[^']*)'", boot).group(1)
    assert check in runs[project_at]  # the bootstrap's import check fails the build too
    # The image holds the project where the RayJob runs it, and every manifest names one tag:
    # the one the Dockerfile's and docs/deploy.md's build command makes.
    workdir = [s["value"] for s in steps if s["instruction"] == "WORKDIR"]
    job = yaml.safe_load((ROOT / "deploy/k8s/rayjob-train.yaml").read_text())
    head = job["spec"]["rayClusterSpec"]["headGroupSpec"]["template"]["spec"]["containers"][0]
    assert workdir == [head["workingDir"]] == ["/opt/poseconvgru"]
    tag = re.search(r"docker build -t (\S+) \.", df.content).group(1)
    assert f"docker build -t {tag} ." in (ROOT / "docs/deploy.md").read_text()
    images = set()
    for name in ("deploy/k8s/raycluster.yaml", "deploy/k8s/rayjob-train.yaml",
                 "deploy/nightly/k8s-cronjob.yaml"):  # fmt: skip
        images |= set(re.findall(r"image: (ghcr\.io/\S+)", (ROOT / name).read_text()))
    assert images == {tag}
    # COPY . . takes the tree but what .dockerignore leaves out: no venv, no outputs.
    ignored = {line for line in (ROOT / ".dockerignore").read_text().splitlines() if line}
    assert {".venv", ".git", "demo-out", "long-out", "bench-out"} <= ignored
    for pkg in ("core", "ingest", "trainer", "deploy", "configs"):
        assert (ROOT / pkg).is_dir() and pkg not in ignored
