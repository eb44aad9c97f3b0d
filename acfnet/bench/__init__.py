"""acfnet.bench."""
