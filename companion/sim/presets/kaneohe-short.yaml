# kaneohe, 90 s: for tests and quick looks.
base: kaneohe
duration_s: 90
