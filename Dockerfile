# syntax=docker/dockerfile:1
# The image every manifest runs (deploy/k8s/*.yaml, deploy/nightly/k8s-cronjob.yaml): the
# official Ray image of the pinned Ray version on Python 3.11 with CUDA, the CUDA build of the
# pinned torch, and this project with its configs, at /opt/poseconvgru.
#   docker build -t ghcr.io/example/poseconvgru:0.1.0 .
#   docker push ghcr.io/example/poseconvgru:0.1.0      # then the manifests can pull it
# tests/test_deploy_files.py checks that the versions here, in pyproject.toml, in
# scripts/bootstrap.sh and in the manifests agree.
ARG RAY_VERSION=2.61.0
FROM rayproject/ray:${RAY_VERSION}-py311-gpu

# The same order as scripts/bootstrap.sh: torch first, so that the project's "torch>=2.4" finds
# it installed. From PyPI, Linux x86_64 torch wheels are the CUDA build.
ARG TORCH_SPEC=torch==2.13.0
RUN pip install --no-cache-dir "${TORCH_SPEC}"

USER root
RUN mkdir -p /opt/poseconvgru && chown ray:users /opt/poseconvgru
USER ray
WORKDIR /opt/poseconvgru
COPY --chown=ray:users . .
# Not editable: the image is the release. The import line fails the build if anything is missing
# (the same check as the last line of scripts/bootstrap.sh).
RUN pip install --no-cache-dir . \
    && python -c 'import core, ingest, trainer, ray, mcap, pyarrow, cv2' \
    && python -c 'import ray, sys; sys.exit(ray.__version__ != "'"${RAY_VERSION}"'")'
