"""Dataset readers and writers (nuScenes, KITTI, blinr's own sequence format)."""
