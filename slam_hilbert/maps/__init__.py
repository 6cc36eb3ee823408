"""The map core: the Hilbert map (SGD on kernel features), its online updates and the
count-grid baseline."""
