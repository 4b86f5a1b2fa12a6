"""armcapd: real-time 3D arm motion from two body-mounted inertial sensors."""

__version__ = "0.1.0"
