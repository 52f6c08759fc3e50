# anahulu, 90 s: for tests and quick looks.
base: anahulu
duration_s: 90
