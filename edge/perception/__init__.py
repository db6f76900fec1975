"""Perception: where the stems are (LiDAR-only clusters, or detections on the image)."""
