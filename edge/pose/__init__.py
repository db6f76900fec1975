"""The vehicle's pose over time in the site frame, and LiDAR points brought into it."""

from edge.pose.deskew import lidar_to_site
from edge.pose.site import SiteFrame
from edge.pose.track import Poses, PoseTrack

__all__ = ["PoseTrack", "Poses", "SiteFrame", "lidar_to_site"]
