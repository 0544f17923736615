"""Compiled kernels: the exact grid nearest-neighbour search and the batched ICP loop."""
