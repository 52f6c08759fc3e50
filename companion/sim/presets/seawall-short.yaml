# seawall, 120 s: for tests and quick looks.
base: seawall
duration_s: 120
