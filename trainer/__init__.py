"""Trainer: PoseConvGRU training, data-parallel on Ray Train (DDP across worker ranks; gloo on
CPUs, NCCL on GPUs) or alone in one process (``--local``).

``trainer.main`` is the command, ``trainer.launch`` the driver (the ``TorchTrainer``, the eval
service as Ray Train's checkpoint validation, Ray's log levels), ``trainer.loop`` one rank's
job as a recipe of named steps: ``trainer.rank`` (set-up), ``trainer.snapshot`` (resume,
checkpoint), ``trainer.steps`` (step, epoch), ``trainer.validate``, ``trainer.retention``,
``trainer.runlog`` (metrics.jsonl, TensorBoard, console lines); beneath them ``trainer.data``,
``trainer.schedule`` (optimizer, learning rate), ``trainer.ema``, ``trainer.ddp``, and
``trainer.config``, ``trainer.checkpoint``, ``trainer.precision``.
"""
