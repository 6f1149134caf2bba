import sys

from mlvq.clients.cli import main

sys.exit(main())
