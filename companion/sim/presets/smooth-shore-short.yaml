# smooth-shore, 120 s: for tests and quick looks.
base: smooth-shore
duration_s: 120
