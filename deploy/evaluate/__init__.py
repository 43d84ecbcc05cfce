"""``evaluate``: metrics of trajectories (``poses``), of checkpoints (``checkpoint``), the eval
service that scores every checkpoint of a run once (``serve``), nightly regression checks
(``nightly``) and a run's HTML report (``report``); the metrics are those of
``core.metric_registry``."""
