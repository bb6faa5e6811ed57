"""odoviz-server: browse, inspect and curate whole trajectories of driving and odometry datasets."""

__version__ = "0.1.0"
