"""Vision front-end: water/sky/land segmentation, boundary extraction, horizon attitude, shoreline points."""
