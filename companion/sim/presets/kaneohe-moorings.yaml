# kaneohe with moored boats and short piers along its banks that neither map has (boats move, a
# vector shoreline has no piers; issue #18): 15 per km of waterline, half of each.
base: kaneohe
terrain: {unmapped_moorings_per_km: 15}
