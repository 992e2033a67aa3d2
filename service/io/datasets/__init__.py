"""Readers of image sequences: KITTI odometry, TUM RGB-D, EuRoC, plain image folders and videos."""

from service.io.datasets.base import DatasetError, Sequence, read_image
from service.io.datasets.detect import open_sequence

__all__ = ["DatasetError", "Sequence", "open_sequence", "read_image"]
