"""AFRG whole-cell tooling: the full stack, dataset collection and experiments."""
