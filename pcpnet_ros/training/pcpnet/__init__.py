"""PCPNet trained self-supervised on windows of past and future scans (train): its config,
cached windows, loss, validation and the Task the shared loop runs (task.py)."""
