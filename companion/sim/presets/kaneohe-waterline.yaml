# kaneohe with the map a user would have: the vector waterline (OpenStreetMap / NOAA), not the
# overhead view; its mangrove-like banks overhang the water by up to 4 m (issue #18).
base: kaneohe
map: {edge: waterline}
