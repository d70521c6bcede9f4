"""Tools over trained policies: the benchmark and the export."""
