# makalii-tide, 180 s: for tests and quick looks.
base: makalii-tide
duration_s: 180
