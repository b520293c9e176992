"""The browser viewer (viser): live during ``vslam run --viewer`` and for saved maps (``vslam view``)."""
