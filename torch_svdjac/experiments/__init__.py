"""Reproductions of the paper's experiments: ``python -m torch_svdjac.experiments --help``."""
