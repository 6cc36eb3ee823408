"""A replay: read, condition, front end, graph, loop closure, map update, outputs."""
