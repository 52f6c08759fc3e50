"""Coastal mission simulator: world (terrain, canopy, waves), vessel motion, sensor models, recordings."""
