"""mocap_gt: ground-truth 6D pose datasets from ordinary camera footage."""

__version__ = "0.1.0"
