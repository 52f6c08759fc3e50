# makalii, 90 s: for tests and quick looks.
base: makalii
duration_s: 90
