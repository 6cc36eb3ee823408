"""The slam-hilbert command line."""
