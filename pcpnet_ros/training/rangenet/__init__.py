"""A RangeNet++ trained on labelled scans as lidar-bonnetal does (train_semantic): its config,
cached scans, loss, validation, lidar-bonnetal folder and the Task the shared loop runs
(task.py)."""
