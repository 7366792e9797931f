"""Height maps to a DSM: multi-view consistency, rasterization, hole filling, views per cell, DSM tiling."""
