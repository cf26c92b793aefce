"""Data sources of scans (KITTI folder, bag, simulator, live topic), one file each."""
