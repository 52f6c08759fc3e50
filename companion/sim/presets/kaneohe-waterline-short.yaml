# kaneohe-waterline, 90 s: for tests and quick looks.
base: kaneohe-short
map: {edge: waterline}
