import sys

from mlvq.cli import main

sys.exit(main())
