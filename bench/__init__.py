"""mlvq.bench."""
