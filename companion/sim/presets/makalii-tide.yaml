# Makali'i at a 0.6 m high tide against maps drawn at mean water level (a chart's datum, OpenStreetMap,
# a satellite mask of another day): on the 1:12 sand the true waterline lies ~7 m inland of the map's,
# on the rock ~1 m. Whatever the estimator takes for the waterline is off across the shore by that.
base: makalii
terrain: {tide_m: 0.6}
