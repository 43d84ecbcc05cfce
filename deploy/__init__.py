"""Deploy: what runs a trained PoseConvGRU, and where.

* ``deploy.evaluate``: the ``evaluate`` command (KITTI metrics of trajectories and checkpoints),
  the evaluation service the trainer calls and the nightly job (``deploy/nightly/``);
* ``deploy export`` (``deploy.export``): a checkpoint -> a model package (``deploy.package``)
  in one of the export formats of ``deploy.formats`` (TorchScript, ONNX);
* ``deploy infer`` (``deploy.infer``): a package or checkpoint (``deploy.runtime``) stepped
  over a camera log (``deploy.sources``) into KITTI / TUM / MCAP trajectories;
* ``deploy/cluster/``, ``deploy/k8s/``: the Ray cluster and KubeRay manifests.
"""
