"""diffhall's benchmarks (and Mitsuba 3 as a peer): run ``python -m benchmarks``."""
