"""mlvq.service."""
