"""Benchmarks of reactive_dmp, side by side with peer libraries. Run them all with ``python -m bench``."""
