"""Stage 1, dataset generation."""
