"""mlvq.encoder."""
