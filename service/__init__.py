"""mlvq.service."""

import os

# gRPC core writes some refusals (a compressed message, for one) straight to stderr, one line
# each and never throttled: 760 of them filled a stderr pipe nobody read, and gRPC calls hung.
# Its log is off unless the operator asks for it (GRPC_VERBOSITY=ERROR, before start-up).
os.environ.setdefault("GRPC_VERBOSITY", "NONE")
