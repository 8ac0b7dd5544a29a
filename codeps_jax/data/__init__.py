"""Data: label tables, the embedded synthetic world, real dataset loaders and camera streams."""
