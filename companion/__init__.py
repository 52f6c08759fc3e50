"""coastal-companion: GPS-free coastline localization for autonomous surface vessels."""

__version__ = "0.1.0"
