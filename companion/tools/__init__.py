"""Command implementations: I/O, plots and tables around the pure core library."""
