"""mlvq.clients."""
