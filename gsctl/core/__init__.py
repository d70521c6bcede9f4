"""The base layer: errors, configuration, actions, result files, plots, and this host."""
