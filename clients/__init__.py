"""mlvq.clients: the Python client of the mlvq service (sync and asyncio) and its command line."""

from mlvq.clients.client import AsyncClient, Client, EvaluateError

__all__ = ["AsyncClient", "Client", "EvaluateError"]
