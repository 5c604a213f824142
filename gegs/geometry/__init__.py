"""Geometry helpers: SE(3) algebra, neighbour search, subsampling, overlap."""
