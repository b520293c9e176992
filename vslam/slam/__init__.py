"""The monocular SLAM pipeline: features, initialization, tracking, local mapping, bundle adjustment."""
