# kaneohe-moorings, 180 s (the length of the independent recordings of issue #18).
base: kaneohe-moorings
duration_s: 180
