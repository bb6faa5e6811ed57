"""Curation cores: adaptive sampling, correspondences, location classes, export records."""
